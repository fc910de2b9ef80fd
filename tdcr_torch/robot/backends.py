"""How the FK's stages run: one interface, one class per backend, resolved once by name.

:class:`TendonRobot` runs every FK through the same path (:meth:`TendonRobot.fk`): the tendon
routing at the strain-solve points, the strain solve, the pose chain and the length integrands,
each a method of its :class:`Backend`; the IK's sensitivity Jacobian adds the strain tangents.
The backend is chosen by name in ``TendonRobot(backend=...)`` from :data:`BACKENDS` (as
torchdiffeq maps solver names to classes) and resolved in the constructor and on every
``.to()``:

* ``"eager"`` — :class:`EagerBackend`: plain torch operations (:mod:`tdcr_torch.robot.statics`,
  :mod:`tdcr_torch.robot.lie`). The reference, any device, and the only one with exact higher
  derivatives (``grad_mode="unroll"``).
* ``"inductor"`` — :class:`InductorBackend`: the stages that record no graph as TorchInductor
  kernels (:mod:`tdcr_torch.robot._fused.inductor`), the rest eager.
* ``"c"`` — :class:`CBackend`: the C kernels registered as differentiable torch operators
  (:mod:`tdcr_torch.robot._fused.ops`: forward and first-derivative backward), CPU.
* ``"auto"`` — the first available of :data:`AUTO` (``"c"``, then ``"eager"``).

A backend with ``fused = True`` (``"c"``) also runs the whole forward in one call
(:meth:`Backend.fk_forward`: the stages, the interpolation and the quadrature in ``csrc/fk.c``,
optionally the tip Jacobian by forward sensitivities), which :class:`TendonRobot` uses for an FK
without a graph and for an implicit-gradient graph (the backward one native call,
``tdcr::fk_backward``); the stages stay the path for the rest and the
reference the tests compare it with.

A backend without exact higher derivatives (``higher_order = False``) hands an FK that records
``grad_mode="unroll"`` gradients to the eager backend (:meth:`Backend.for_graph`). Results agree
between backends to rounding (tests compare every output field and the gradients).

Layouts are the kernels' (structure of arrays): routing components ``[r_x, r_y, ṙ_x, ṙ_y]``,
each ``(N, B|1, P)``; strains ``(6, B, P)`` at the solve points; pose-chain strains
``(6, S, B)`` at the nodes and ``(6, S−1, B)`` at the segment midpoints.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..utils.threads import thread_count
from .lie import compose_chain, magnus4_simpson, se3_exp
from .modes import GradMode
from .routing import routing, routing_aos, routing_soa
from .statics import linear_strain_guess_soa, solve_strains, strain_tangents

__all__ = ["Backend", "EagerBackend", "InductorBackend", "CBackend", "BACKENDS", "AUTO", "resolve_backend"]

FK_BLOCK = 16  # configurations per block of the one-call FK (csrc/fk.c: BC)


def _records(*ts: Tensor) -> bool:
    """Whether an operation on ``ts`` records an autograd graph."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in ts)


class Backend:
    """The FK stages. Subclasses override what they run differently; the defaults are eager.

    Attributes:
        name: the registry name.
        higher_order: exact second derivatives through the FK (``grad_mode="unroll"``).
        chunk_points: integration points per FK chunk (bounds the memory of one chunk).
        fused: an FK that records no graph runs :meth:`fk_forward` (one call) instead of the
            stages.
    """

    name = "eager"
    higher_order = True
    chunk_points = 16384
    fused = False

    @classmethod
    def unavailable(cls, dtype: torch.dtype, device_type: str, n_tendons: int) -> str | None:
        """Why this backend cannot run a robot with ``n_tendons`` in ``dtype`` on
        ``device_type`` (one line), or ``None`` when it can."""
        return None

    def for_graph(self, graph: bool, grad_mode: GradMode) -> "Backend":
        """The backend that runs an FK recording ``grad_mode`` gradients (``graph``): this one,
        or the eager one where this one has no exact higher derivatives."""
        if graph and grad_mode is GradMode.UNROLL and not self.higher_order:
            return EagerBackend()
        return self

    def fk_forward(self, q: Tensor, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool,
                   tol: float, max_iter: int, nthreads: int, jacobian: bool = False) -> tuple[Tensor, ...]:
        """The whole FK forward of ``q (B, n_q)`` in one call, from the robot's plan
        (``TendonRobot._fused_plan``), for backends with ``fused``: rotations ``(B, S, 3, 3)``,
        positions ``(B, S, 3)``, node strains ``(B, S, 6)``, tendon lengths ``(B, N)``, backbone
        length ``(B,)``, residual ``(B,)``, converged ``(B,)``, with insertion the nodes' ``s``,
        ``σ`` ``(B, S)`` (else anything: the robot has them), the most Newton iterations
        (``int()`` of it), with ``jacobian`` the tip Jacobian by forward sensitivities
        ``(B, 3, n_q)`` (else anything), and the tip ``(B, 3)`` as an output of its own where the
        call records a graph (``None``: the robot takes the last node's positions). Without a
        graph where ``q`` needs none."""
        raise NotImplementedError(f"backend {self.name!r} has no one-call forward")

    def fk_vjp(self, q: Tensor, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool,
               tol: float, max_iter: int, nthreads: int) -> tuple | None:
        """:meth:`fk_forward`'s outputs for ``q (B, n_q)`` without a graph, rotations to the most
        Newton iterations (no Jacobian, no tip of its own), and the pullback of its positions,
        ``gp (B, S, 3) -> (B, n_q)``: the
        operator's forward (saving what its backward reads) and its backward called eagerly,
        for backends that have them; ``None``: the caller differentiates through autograd."""
        return None

    def fk_threads(self, batch: int, points: int) -> int:
        """The threads :meth:`fk_forward` runs ``batch`` configurations of ``points`` integration
        points each on: by work size (:func:`tdcr_torch.utils.threads.thread_count`)."""
        return thread_count(batch * points)

    def lm_one(self, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, fk_tol: float,
               fk_max_iter: int, x: Tensor, q: Tensor, start, lo: Tensor, hi: Tensor, rotation: bool, tol: float,
               max_iter: int, lam0: float) -> tuple | None:
        """One float64 target's LM solve in one call on :meth:`fk_forward`'s plan
        (:func:`tdcr_torch.robot._fused.native.lm_one`: its arguments and returns), for backends
        that have it; ``None``: the caller runs :func:`tdcr_torch.robot.ik._lm_one`'s own loop."""
        return None

    def lm_batch(self, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, fk_tol: float,
                 fk_max_iter: int, x: Tensor, q: Tensor, start, lo: Tensor, hi: Tensor, rotation: bool, tol: float,
                 max_iter: int, lam0: float, keep: bool) -> tuple | None:
        """A batch of float64 targets' LM solves in one call on :meth:`fk_forward`'s plan
        (:func:`tdcr_torch.robot._fused.native.lm_batch`: its arguments and returns), for backends
        that have it; ``None``: the caller runs :func:`tdcr_torch.robot.ik._lm`'s own loop."""
        return None

    def routing(self, theta_c: Tensor, dist_c: Tensor, sigma: Tensor) -> list[Tensor]:
        """Routing components ``[r_x, r_y, ṙ_x, ṙ_y]``, each ``(N, B, P)``, at material arc
        lengths ``sigma (B, P)`` (m), differentiable in ``sigma``."""
        return routing_soa(*routing(theta_c, dist_c, sigma))

    def strain_solve(self, tau: Tensor, parts: list[Tensor], kse: Tensor, kbt: Tensor, tol: float, max_iter: int,
                     grad_mode: GradMode) -> tuple[Tensor, Tensor, int]:
        """Strains ``(6, B, P)`` solving the local equilibrium for tensions ``tau (B, N)`` and the
        routing ``parts``; the last relative Newton correction ``(B,)``; the iterations used
        (largest over the batch)."""
        r, rd = routing_aos(parts)
        sol = solve_strains(tau, r, rd, kse, kbt, tol=tol, max_iter=max_iter, grad_mode=grad_mode)
        return sol.x.permute(2, 0, 1), sol.step, sol.iterations

    def pose_chain(self, nodes: Tensor, mids: Tensor, h: Tensor, R0: Tensor) -> tuple[Tensor, Tensor]:
        """Node rotations ``(B, S, 3, 3)`` and positions ``(B, S, 3)`` from the strains at the nodes
        ``(6, S, B)`` and segment midpoints ``(6, S−1, B)``, the segment length ``h (B|1,)`` (m) and
        the base frame ``R0 (B, 3, 3)``: fourth-order Magnus steps, exact SE(3) exponentials and
        their composition."""
        B = nodes.shape[-1]
        a, m = nodes.permute(2, 1, 0), mids.permute(2, 1, 0)  # (B, S, 6), (B, S-1, 6)
        Rj, tj = se3_exp(*magnus4_simpson(a[:, :-1], m, a[:, 1:], h.expand(B)[:, None]))
        return compose_chain(R0, Rj, tj)

    def tendon_speeds(self, xs: Tensor, parts: list[Tensor]) -> tuple[Tensor, Tensor]:
        """The length integrands ``|ṗ_i| (N, B, P)`` and ``|v| (B, P)`` from strains ``(6, B, P)``."""
        from ._fused.inductor import tendon_speeds

        return tendon_speeds(xs, *parts)

    def strain_tangents(self, x: Tensor, tau: Tensor, theta_c: Tensor, dist_c: Tensor, sigma: Tensor, shared: bool,
                        kse: Tensor, kbt: Tensor) -> Tensor:
        """``∂x/∂τ (N, 6, B, S)`` at solved strains ``x (B, S, 6)`` (nodes at material arc lengths
        ``sigma (B, S)``, the same for every configuration when ``shared``): the implicit function
        theorem per node. No graph."""
        r, rd = routing(theta_c, dist_c, sigma)  # (B, S, N, 3)
        return strain_tangents(x, tau, r, rd, kse, kbt).permute(3, 2, 0, 1)


class EagerBackend(Backend):
    """Plain torch operations: the reference (see :class:`Backend`)."""


class InductorBackend(Backend):
    """TorchInductor kernels (:mod:`tdcr_torch.robot._fused.inductor`) for the stages that record
    no graph; eager where a graph is recorded (so the gradients are the eager ones). The first
    calls per dtype compile."""

    name = "inductor"
    chunk_points = 2**20

    @classmethod
    def unavailable(cls, dtype, device_type, n_tendons):
        from ._fused.inductor import compile_available

        if not compile_available(device_type):
            return "'inductor' needs g++/clang++ (CPU) or triton (CUDA); use backend='eager'"
        return None

    def strain_solve(self, tau, parts, kse, kbt, tol, max_iter, grad_mode):
        if _records(tau, *parts):
            return super().strain_solve(tau, parts, kse, kbt, tol, max_iter, grad_mode)
        from ._fused.inductor import compiled

        step_fn = compiled("newton_step")
        with torch.no_grad():  # one grad mode for the compiled kernels: no recompile per caller's mode
            ts = tau.T[..., None].contiguous()
            xs = linear_strain_guess_soa(tau, parts[0], parts[1], kse, kbt)
            step = torch.full(tau.shape[:-1], float("inf"), dtype=tau.dtype, device=tau.device)
            it = 0
            while it < max_iter:
                xs, step = step_fn(xs, ts, *parts, kse, kbt)
                it += 1
                if float(step.max()) < tol:
                    break
        return xs, step, it

    def pose_chain(self, nodes, mids, h, R0):
        if _records(nodes, mids, h, R0):
            return super().pose_chain(nodes, mids, h, R0)
        from ._fused.inductor import compiled, pose_chain

        B = nodes.shape[-1]
        with torch.no_grad():
            return pose_chain(nodes[:, :-1].contiguous(), mids.contiguous(), nodes[:, 1:].contiguous(),
                              h.expand(B)[:, None].T, R0, exp_fn=compiled("segment_exp"))

    def tendon_speeds(self, xs, parts):
        if _records(xs, *parts):
            return super().tendon_speeds(xs, parts)
        from ._fused.inductor import compiled

        with torch.no_grad():
            return compiled("tendon_speeds")(xs.contiguous(), *parts)

    def strain_tangents(self, x, tau, theta_c, dist_c, sigma, shared, kse, kbt):
        from ._fused.inductor import compiled

        with torch.no_grad():
            r, rd = routing(theta_c, dist_c, sigma)  # (B, S, N, 3)
            return compiled("strain_tangents")(x.permute(2, 0, 1).contiguous(), tau.T[..., None].contiguous(),
                                               *routing_soa(r, rd), kse, kbt)


class CBackend(Backend):
    """The C kernels as torch operators (``torch.ops.tdcr.*``), forward and backward (first
    derivatives: the strain solve's backward is the implicit function theorem). CPU; built at
    first use with the system C compiler, then cached on disk."""

    name = "c"
    higher_order = False
    chunk_points = 2**20
    fused = True

    @classmethod
    def unavailable(cls, dtype, device_type, n_tendons):
        from ._fused import native

        if not (device_type == "cpu" and native.available(dtype, n_tendons)):
            return ("'c' needs the robot on the CPU and a C compiler (cc/gcc/clang) for the native kernels; use "
                    "backend='auto', 'inductor' or 'eager'")
        return None

    def fk_forward(self, q, layout, consts, n_tendons, n_nodes, insertion, tol, max_iter, nthreads, jacobian=False):
        """``tdcr::fk_forward`` (:mod:`tdcr_torch.robot._fused.ops`). Run eagerly without a graph,
        the operator's implementation is called without the dispatcher, whose cost is half the C
        call's for one configuration; recording a graph or traced by ``torch.compile``, the
        operator (with its backward, ``tdcr::fk_backward``)."""
        from ._fused import native, ops  # noqa: F401  (registers torch.ops.tdcr)

        graph = _records(q)
        if graph or torch.compiler.is_compiling():
            out = torch.ops.tdcr.fk_forward(q, layout, consts, n_tendons, n_nodes, insertion, float(tol),
                                            int(max_iter), int(nthreads), bool(jacobian), graph)
            return (*out[:11], out[12])
        return (*native.fk_forward(q, layout, consts, n_tendons, n_nodes, insertion, float(tol), int(max_iter),
                                   int(nthreads), bool(jacobian))[:11], None)

    def fk_vjp(self, q, layout, consts, n_tendons, n_nodes, insertion, tol, max_iter, nthreads):
        """``tdcr::fk_forward`` with ``save`` and ``tdcr::fk_backward`` (the positions' cotangent
        only), their implementations called as autograd calls them, without its engine (at B = 1
        the engine and the dispatcher cost several times the two C calls)."""
        from ._fused import native

        q = q.contiguous()
        out = native.fk_forward(q, layout, consts, n_tendons, n_nodes, insertion, float(tol), int(max_iter),
                                int(nthreads), False, True)
        Rs, ps, xs = out[0], out[1], out[11]

        def pullback(gp: Tensor) -> Tensor:
            return native.fk_backward(q, layout, consts, xs, Rs, ps, None, gp, None, None, None, None, None,
                                      int(nthreads))

        return list(out[:10]), pullback

    def fk_threads(self, batch, points):
        """Every thread from two blocks of configurations on: ``csrc/fk.c`` hands out blocks of
        :data:`FK_BLOCK` configurations as threads free up, so a thread the OS deschedules holds
        back one block, not a share of the batch, and a second thread pays from the second block
        on (``scripts/bench_fk_threads.py``: at B = 32-144 two threads take 0.57-0.76x the time of
        one on a quiet machine, 1.01-1.07x with the other core busy)."""
        return max(1, min(torch.get_num_threads(), -(-int(batch) // FK_BLOCK)))

    def lm_one(self, layout, consts, n_tendons, n_nodes, insertion, fk_tol, fk_max_iter, x, q, start, lo, hi, rotation,
               tol, max_iter, lam0):
        """``csrc/lm.c``: the loop and its host step in C, every trial's FK and Jacobian one
        ``fk_block`` (no torch operation between the trials)."""
        from ._fused import native

        return native.lm_one(layout, consts, n_tendons, n_nodes, insertion, fk_tol, fk_max_iter, x, q, start, lo, hi,
                             rotation, tol, max_iter, lam0)

    def lm_batch(self, layout, consts, n_tendons, n_nodes, insertion, fk_tol, fk_max_iter, x, q, start, lo, hi,
                 rotation, tol, max_iter, lam0, keep):
        """``csrc/lm.c``: the lockstep loop and its host steps in C, each iteration's trials one
        forward call on :meth:`fk_threads` of them (no torch operation between the iterations)."""
        from ._fused import native

        return native.lm_batch(layout, consts, n_tendons, n_nodes, insertion, fk_tol, fk_max_iter, x, q, start, lo, hi,
                               rotation, tol, max_iter, lam0, keep, torch.get_num_threads())

    def routing(self, theta_c, dist_c, sigma):
        from ._fused import ops  # noqa: F401  (registers torch.ops.tdcr)

        return list(torch.ops.tdcr.routing(theta_c, dist_c, sigma).unbind(0))

    def strain_solve(self, tau, parts, kse, kbt, tol, max_iter, grad_mode):
        from ._fused import ops  # noqa: F401

        x, step, iters = torch.ops.tdcr.strain_solve(tau, *parts, kse, kbt, None, float(tol), int(max_iter))
        return x, step, int(iters.max()) if iters.numel() else 0

    def pose_chain(self, nodes, mids, h, R0):
        from ._fused import ops  # noqa: F401

        return torch.ops.tdcr.pose_chain(nodes, mids, h, R0)

    def tendon_speeds(self, xs, parts):
        from ._fused import ops  # noqa: F401

        return torch.ops.tdcr.tendon_speeds(xs, *parts)

    def strain_tangents(self, x, tau, theta_c, dist_c, sigma, shared, kse, kbt):
        from ._fused import native

        sig = sigma[:1] if shared else sigma  # one routing for the whole batch
        parts = native.routing_soa(theta_c, dist_c, sig.contiguous())
        return native.strain_tangents(x.permute(2, 0, 1).contiguous(), tau.T.contiguous(), *parts, kse, kbt)


BACKENDS: dict[str, type[Backend]] = {"eager": EagerBackend, "inductor": InductorBackend, "c": CBackend}
AUTO = ("c", "eager")  # what "auto" tries, in order


def resolve_backend(name: str, dtype: torch.dtype, device, n_tendons: int) -> Backend:
    """The backend ``name`` (a key of :data:`BACKENDS` or ``"auto"``) for a robot with
    ``n_tendons`` in ``dtype`` on ``device``; a one-line ``ValueError`` starting ``backend:`` when
    it is unknown or cannot run there."""
    device_type = torch.device(device or "cpu").type
    if name == "auto":
        name = next(n for n in AUTO if BACKENDS[n].unavailable(dtype, device_type, n_tendons) is None)
    if name not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(repr(b) for b in ('auto', *BACKENDS))}, got {name!r}")
    why = BACKENDS[name].unavailable(dtype, device_type, n_tendons)
    if why is not None:
        raise ValueError(f"backend: {why}")
    return BACKENDS[name]()
