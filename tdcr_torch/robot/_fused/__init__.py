"""The fast paths of the FK, private: the C kernels (:mod:`.native`, called through ``ctypes``),
the same kernels registered as differentiable torch operators (:mod:`.ops`, ``torch.ops.tdcr.*``)
and the TorchInductor kernels (:mod:`.inductor`). Users reach them through a backend
(:mod:`tdcr_torch.robot.backends`, ``TendonRobot(backend=...)``), never directly."""
