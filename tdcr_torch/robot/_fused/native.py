"""Native (C) kernels of the FK hot path, built at first use and called through ``ctypes``.

The ``"c"`` backend (:class:`tdcr_torch.robot.backends.CBackend`) calls these through the
operators of :mod:`tdcr_torch.robot._fused.ops`:

* :func:`newton_solve` — the Newton iterations of the local equilibrium (the equations of
  :mod:`tdcr_torch.robot.statics`): residual, 6×6 Jacobian and its ``LDLᵀ`` solve per point in
  registers, vectorized along the points, each configuration iterating to its own tolerance;
* :func:`strain_tangents` — ``∂x/∂τ`` at the solution (the IK's sensitivity Jacobian);
* :func:`strain_adjoint` — the solve's backward (implicit function theorem: ``λ = J⁻¹ x̄``, then
  the tensions' and the routing's cotangents);
* :func:`routing_soa` — tendon routing and its derivative (per-configuration with insertion);
* :func:`tendon_speeds` — the integrands of the tendon and backbone lengths;
* :func:`pose_chain` — fourth-order Magnus step, exact SE(3) exponential and composition along
  the rod in one pass (segments outside, a block of configurations inside), writing the FK's
  output layout;
* :func:`fk_forward` — the whole FK forward in one call: these stages, the linear guess, the
  interpolation to the node grid and the quadrature of the lengths, segment by segment, per
  block of configurations (``csrc/fk.c``, which includes the sources of the others);
* :func:`lm_one` — one target's damped least-squares IK solve (float64) in one call: the loop
  of :func:`tdcr_torch.robot.ik._lm_one` on that forward (``csrc/lm.c``, included by ``fk.c``).
* :func:`lm_batch` — a batch of targets' solves (float64) in one call: the lockstep loop of
  :func:`tdcr_torch.robot.ik._lm`, each row's step that host step, each iteration's trials one
  forward call.

They compute what :mod:`tdcr_torch.robot._fused.inductor` (TorchInductor) computes; tests check both
against the eager FK. Why C: a Newton step that keeps its 21 Jacobian entries in registers is one
pass over memory (TorchInductor's kernel stored ~45 intermediates per point), and the pose chain
is ``2K`` tiny batched products in torch.

Build: the sources in ``csrc/`` are compiled at first use by :mod:`tdcr_torch.utils.cbuild`
(system C compiler, cached on disk; the build time is in the README) and run on torch's
OpenMP threads. If no compiler works, :func:`available` is ``False`` (with one warning) and the
``"auto"`` backend resolves to ``"eager"`` (:mod:`tdcr_torch.robot.backends`).
"""

from __future__ import annotations

import ctypes
import functools
import subprocess
import warnings
from pathlib import Path

import torch
from torch import Tensor

from ...utils import cbuild

__all__ = ["available"]  # the rest is called by the operators of ops.py and the C backend

_CSRC = Path(__file__).with_name("csrc")
_TYPES = {torch.float64: "double", torch.float32: "float"}
_P, _I64 = ctypes.c_void_p, ctypes.c_int64
_SIGNATURES = {  # kernel -> C argument types (see the sources in csrc/)
    "pose_chain": [_I64, _I64, _P, _I64, _I64, _P, _I64, _I64, _P, _I64, _P, _I64, _P, _P, ctypes.c_int],
    "newton_solve": [_I64, _I64, _P, _P, _P, _P, _P, _P, _I64, _P, _P, ctypes.c_double, _I64, _P, _P, ctypes.c_int],
    "strain_tangents": [_I64, _I64, _P, _P, _P, _P, _P, _P, _I64, _P, _P, _P, ctypes.c_int],
    "tendon_speeds": [_I64, _I64, _P, _P, _P, _P, _P, _I64, _P, _P, ctypes.c_int],
    "routing": [_I64, _I64, _I64, _I64, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int],
    "strain_adjoint": [_I64, _I64, _P, _P, _P, _P, _P, _P, _I64, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int,
                       ctypes.c_int],
    "routing_backward": [_I64, _I64, _I64, _I64, _P, _P, _P, _P, _P, ctypes.c_int],
    "tendon_speeds_backward": [_I64, _I64, _P, _P, _P, _P, _P, _I64, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int,
                               ctypes.c_int],
    "pose_chain_backward": [_I64, _I64, _P, _I64, _I64, _P, _I64, _I64, _P, _I64, _P, _P, _P, _P, _P, _P, _P, _P,
                            ctypes.c_int],
    "fk_forward": [_I64, _P, _P, _P, ctypes.c_double, _I64, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int],
    "fk_backward": [_I64, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int],
    "lm_one": [_P, _P, ctypes.c_double, _I64, _P, _P, _P, _P, ctypes.c_int, _P, _P, ctypes.c_int, ctypes.c_double,
               _I64, ctypes.c_double, _P, _P, _P, _P, _P, _P, _P, _P],
    "lm_batch": [_P, _P, ctypes.c_double, _I64, _I64, _P, _P, _P, _P, ctypes.c_int, _P, _P, ctypes.c_int,
                 ctypes.c_double, _I64, ctypes.c_double, ctypes.c_int, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P,
                 ctypes.c_int],
}
_RESTYPES = {"fk_forward": ctypes.c_int64, "fk_backward": ctypes.c_int64, "lm_one": ctypes.c_int64,
             "lm_batch": ctypes.c_int64}  # the others: none
_SOURCES = {"pose_chain": "pose_chain.c", "newton_solve": "strain_local.c", "strain_tangents": "strain_local.c",
            "tendon_speeds": "strain_local.c", "routing": "routing.c", "strain_adjoint": "strain_local.c",
            "pose_chain_backward": "pose_chain.c", "tendon_speeds_backward": "strain_local.c",
            "routing_backward": "routing.c", "fk_forward": "fk.c", "fk_backward": "fk.c", "lm_one": "fk.c",
            "lm_batch": "fk.c"}


@functools.lru_cache(maxsize=None)
def _lib(kernel: str, real: str, n_tendons: int = 0):
    defines = {"REAL": real} if n_tendons == 0 else {"REAL": real, "NT": n_tendons}
    fn = getattr(cbuild.load(_CSRC / _SOURCES[kernel], defines), f"tdcr_{kernel}")
    fn.argtypes = _SIGNATURES[kernel]
    fn.restype = _RESTYPES.get(kernel)
    return fn


@functools.lru_cache(maxsize=None)
def available(dtype: torch.dtype = torch.float64, n_tendons: int | None = None) -> bool:
    """Whether the native pose chain (and, given ``n_tendons``, the strain kernels for that many
    tendons) can be used for ``dtype`` here. Builds them on the first call (about a second in
    all; then cached on disk)."""
    if dtype not in _TYPES:
        return False
    try:
        _lib("pose_chain", _TYPES[dtype])
        _lib("routing", _TYPES[dtype])
        if n_tendons is not None:
            _lib("newton_solve", _TYPES[dtype], int(n_tendons))
        return True
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        warnings.warn(f"tdcr_torch: native kernels unavailable ({e}); using the torch ones", RuntimeWarning)
        return False


def _check_cpu(name: str, *ts: Tensor) -> None:
    for t in ts:
        if t.device.type != "cpu" or t.dtype != ts[0].dtype or t.dtype not in _TYPES:
            raise ValueError(f"native {name}: needs float32/float64 CPU tensors of one dtype, got {t.dtype} on {t.device}")


def _routing_args(name: str, N: int, B: int, P: int, parts) -> tuple[list, int]:
    """Contiguous routing components ``(N, B|1, P)`` and their batch stride (``P`` or 0)."""
    parts = [c.contiguous() for c in parts]
    if any(tuple(c.shape) not in ((N, 1, P), (N, B, P)) or c.shape != parts[0].shape for c in parts):
        raise ValueError(f"native {name}: routing shapes {[tuple(c.shape) for c in parts]} do not match "
                         f"(N, B|1, P) = ({N}, {B}|1, {P})")
    return parts, (P if parts[0].shape[1] == B and B > 1 else 0)


def _batch_last(t: Tensor, B: int) -> Tensor:
    """``t`` with a unit batch stride (last dimension), as the pose-chain kernels read it; any
    other strides are kept."""
    return t.contiguous() if t.stride(-1) != 1 and B > 1 else t


def newton_solve(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
                 kse: Tensor, kbt: Tensor, *, tol: float, max_iter: int) -> tuple[Tensor, Tensor, Tensor]:
    """Newton iterations of the local equilibrium in C, updating ``x`` **in place**: each
    configuration iterates (its points and routing staying in cache) until its correction's
    max-norm relative to ``max(1, |x|_∞)`` is below ``tol``, at most ``max_iter`` times.

    Args:
        x: strains ``(6, B, P)``, contiguous (overwritten with the new strains).
        tau: tensions ``(N, B, 1)`` or ``(N, B)``.
        rx, ry, rdx, rdy: routing components ``(N, B|1, P)``.
        kse, kbt: stiffness diagonals ``(3,)``.

    Returns:
        ``x``, the last step per configuration ``(B,)`` (NaN where a strain is not finite) and the
        iterations done per configuration ``(B,)`` (int64).
    """
    _check_cpu("newton_solve", x, tau, rx, ry, rdx, rdy, kse, kbt)
    _, B, P = x.shape
    N = tau.shape[0]
    if not x.is_contiguous():
        raise ValueError("native newton_solve: x must be contiguous (it is updated in place)")
    if max_iter < 1:
        raise ValueError(f"native newton_solve: max_iter must be >= 1, got {max_iter}")
    parts, rb = _routing_args("newton_solve", N, B, P, (rx, ry, rdx, rdy))
    tau, kse, kbt = tau.reshape(N, B).contiguous(), kse.contiguous(), kbt.contiguous()
    step = torch.empty(B, dtype=x.dtype)
    iters = torch.empty(B, dtype=torch.int64)
    _lib("newton_solve", _TYPES[x.dtype], N)(B, P, x.data_ptr(), tau.data_ptr(), *(c.data_ptr() for c in parts), rb,
                                              kse.data_ptr(), kbt.data_ptr(), float(tol), int(max_iter),
                                              step.data_ptr(), iters.data_ptr(), torch.get_num_threads())
    return x, step, iters


def newton_step(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
                kse: Tensor, kbt: Tensor) -> tuple[Tensor, Tensor]:
    """One Newton step, :func:`tdcr_torch.robot._fused.inductor.newton_step` in C (:func:`newton_solve`
    with ``max_iter = 1``), updating ``x`` in place. Returns ``x`` and the step ``(B,)``."""
    x, step, _ = newton_solve(x, tau, rx, ry, rdx, rdy, kse, kbt, tol=0.0, max_iter=1)
    return x, step


def strain_tangents(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
                    kse: Tensor, kbt: Tensor) -> Tensor:
    """:func:`tdcr_torch.robot._fused.inductor.strain_tangents` in C: ``∂x/∂τ_n`` at a solution
    ``x (6, B, P)``; returns ``(N, 6, B, P)``."""
    _check_cpu("strain_tangents", x, tau, rx, ry, rdx, rdy, kse, kbt)
    _, B, P = x.shape
    N = tau.shape[0]
    parts, rb = _routing_args("strain_tangents", N, B, P, (rx, ry, rdx, rdy))
    x, tau, kse, kbt = x.contiguous(), tau.reshape(N, B).contiguous(), kse.contiguous(), kbt.contiguous()
    out = torch.empty(N, 6, B, P, dtype=x.dtype)
    _lib("strain_tangents", _TYPES[x.dtype], N)(B, P, x.data_ptr(), tau.data_ptr(), *(c.data_ptr() for c in parts),
                                                 rb, kse.data_ptr(), kbt.data_ptr(), out.data_ptr(),
                                                 torch.get_num_threads())
    return out


def strain_adjoint(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor, kse: Tensor,
                   kbt: Tensor, gx: Tensor, want_routing: bool) -> tuple[Tensor, list[Tensor]]:
    """Backward of :func:`newton_solve` at a solution ``x (6, B, P)`` for the cotangent
    ``gx (6, B, P)``: per point ``(N, B, P)``, the tensions' cotangents and (with
    ``want_routing``, else empty tensors) those of ``rx, ry, rdx, rdy`` (see ``csrc/strain_local.c``)."""
    _check_cpu("strain_adjoint", x, tau, rx, ry, rdx, rdy, kse, kbt, gx)
    _, B, P = x.shape
    N = tau.shape[0]
    parts, rb = _routing_args("strain_adjoint", N, B, P, (rx, ry, rdx, rdy))
    x, gx = x.contiguous(), gx.contiguous()
    tau, kse, kbt = tau.reshape(N, B).contiguous(), kse.contiguous(), kbt.contiguous()
    gtau = torch.empty(N, B, P, dtype=x.dtype)
    gr = [torch.empty(N, B, P, dtype=x.dtype) if want_routing else torch.empty(0, dtype=x.dtype) for _ in range(4)]
    _lib("strain_adjoint", _TYPES[x.dtype], N)(B, P, x.data_ptr(), tau.data_ptr(), *(c.data_ptr() for c in parts), rb,
                                                kse.data_ptr(), kbt.data_ptr(), gx.data_ptr(), gtau.data_ptr(),
                                                *(g.data_ptr() for g in gr), int(bool(want_routing)),
                                                torch.get_num_threads())
    return gtau, gr


def pose_chain_backward(nodes: Tensor, mids: Tensor, h: Tensor, Rs: Tensor, ps: Tensor, gR: Tensor | None,
                        gp: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Backward of :func:`pose_chain` (see ``csrc/pose_chain.c``): from its inputs, its outputs
    ``Rs (B, K+1, 3, 3)``, ``ps (B, K+1, 3)`` and their cotangents ``gR``, ``gp`` (``None``: zero), the cotangents
    of ``nodes (6, K+1, B)``, ``mids (6, K, B)`` (contiguous), ``h`` (shaped like ``h``) and
    ``R0 (B, 3, 3)``."""
    _check_cpu("pose_chain_backward", nodes, mids, h, Rs, ps, *(t for t in (gR, gp) if t is not None))
    _, S, B = nodes.shape
    K = S - 1
    if (tuple(mids.shape) != (6, K, B) or tuple(Rs.shape) != (B, S, 3, 3) or tuple(ps.shape) != (B, S, 3)
            or (gR is not None and gR.shape != Rs.shape) or (gp is not None and gp.shape != ps.shape)
            or h.numel() not in (1, B)):
        raise ValueError(f"native pose_chain_backward: shapes nodes {tuple(nodes.shape)}, mids {tuple(mids.shape)}, "
                         f"h {tuple(h.shape)}, Rs {tuple(Rs.shape)}, ps {tuple(ps.shape)} do not match")
    nodes, mids = _batch_last(nodes, B), _batch_last(mids, B)
    hf = h.reshape(-1).contiguous()
    Rs, ps = Rs.contiguous(), ps.contiguous()
    gR, gp = (None if t is None else t.contiguous() for t in (gR, gp))
    dt = nodes.dtype
    g_nodes, g_mids = torch.empty(6, S, B, dtype=dt), torch.empty(6, K, B, dtype=dt)
    gh, gR0 = torch.empty(B, dtype=dt), torch.empty(B, 3, 3, dtype=dt)
    _lib("pose_chain_backward", _TYPES[dt])(B, K, nodes.data_ptr(), nodes.stride(0), nodes.stride(1), mids.data_ptr(),
                                            mids.stride(0), mids.stride(1), hf.data_ptr(), 1 if hf.numel() > 1 else 0,
                                            Rs.data_ptr(), ps.data_ptr(), None if gR is None else gR.data_ptr(),
                                            None if gp is None else gp.data_ptr(),
                                            g_nodes.data_ptr(), g_mids.data_ptr(), gh.data_ptr(), gR0.data_ptr(),
                                            torch.get_num_threads())
    gh = gh.sum().reshape(h.shape) if h.numel() == 1 else gh.reshape(h.shape)
    return g_nodes, g_mids, gh, gR0


def tendon_speeds(x: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`tdcr_torch.robot._fused.inductor.tendon_speeds` in C: ``|ṗ_i| (N, B, P)`` and
    ``|v| (B, P)`` from strains ``x (6, B, P)``."""
    _check_cpu("tendon_speeds", x, rx, ry, rdx, rdy)
    _, B, P = x.shape
    N = rx.shape[0]
    parts, rb = _routing_args("tendon_speeds", N, B, P, (rx, ry, rdx, rdy))
    x = x.contiguous()
    na = torch.empty(N, B, P, dtype=x.dtype)
    nv = torch.empty(B, P, dtype=x.dtype)
    _lib("tendon_speeds", _TYPES[x.dtype], N)(B, P, x.data_ptr(), *(c.data_ptr() for c in parts), rb,
                                               na.data_ptr(), nv.data_ptr(), torch.get_num_threads())
    return na, nv


def tendon_speeds_backward(x: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor, gna: Tensor, gnv: Tensor,
                           want_routing: bool) -> tuple[Tensor, list[Tensor]]:
    """Backward of :func:`tendon_speeds`: the strains' cotangent ``(6, B, P)`` and, with
    ``want_routing`` (else empty tensors), the routing components' per point ``(N, B, P)``."""
    _check_cpu("tendon_speeds_backward", x, rx, ry, rdx, rdy, gna, gnv)
    _, B, P = x.shape
    N = rx.shape[0]
    parts, rb = _routing_args("tendon_speeds_backward", N, B, P, (rx, ry, rdx, rdy))
    x, gna, gnv = x.contiguous(), gna.contiguous(), gnv.contiguous()
    gx = torch.empty(6, B, P, dtype=x.dtype)
    gr = [torch.empty(N, B, P, dtype=x.dtype) if want_routing else torch.empty(0, dtype=x.dtype) for _ in range(4)]
    _lib("tendon_speeds_backward", _TYPES[x.dtype], N)(B, P, x.data_ptr(), *(c.data_ptr() for c in parts), rb,
                                                        gna.data_ptr(), gnv.data_ptr(), gx.data_ptr(),
                                                        *(g.data_ptr() for g in gr), int(bool(want_routing)),
                                                        torch.get_num_threads())
    return gx, gr


def routing_soa(theta_c: Tensor, dist_c: Tensor, s: Tensor) -> list[Tensor]:
    """:func:`tdcr_torch.robot.routing.routing` followed by
    :func:`tdcr_torch.robot._fused.inductor.routing_soa`, in C: ``[r_x, r_y, ṙ_x, ṙ_y]``, each
    ``(N, B, P)``, at material arc lengths ``s (B, P)`` (m) from the ``(N, K)`` polynomial
    coefficients of ``θ(σ)`` and ``D(σ)``."""
    _check_cpu("routing", s, theta_c, dist_c)
    B, P = s.shape
    N = theta_c.shape[0]
    if theta_c.ndim != 2 or dist_c.ndim != 2 or dist_c.shape[0] != N:
        raise ValueError(f"native routing: theta_c {tuple(theta_c.shape)} and dist_c {tuple(dist_c.shape)} "
                         "must both be (N, K)")
    KC = max(theta_c.shape[1], dist_c.shape[1])  # zero-pad the higher orders to a common length
    theta_c = torch.nn.functional.pad(theta_c, (0, KC - theta_c.shape[1])).contiguous()
    dist_c = torch.nn.functional.pad(dist_c, (0, KC - dist_c.shape[1])).contiguous()
    s = s.contiguous()
    out = torch.empty(4, N, B, P, dtype=s.dtype)
    _lib("routing", _TYPES[s.dtype])(B, P, N, KC, s.data_ptr(), theta_c.data_ptr(), dist_c.data_ptr(),
                                     *(out[i].data_ptr() for i in range(4)), torch.get_num_threads())
    return list(out.unbind(0))


def routing_backward(theta_c: Tensor, dist_c: Tensor, s: Tensor, g: Tensor) -> Tensor:
    """Backward of :func:`routing_soa` with respect to ``s (B, P)``, from the cotangent
    ``g (4, N, B, P)`` of its stacked outputs (see ``csrc/routing.c``). Returns ``(B, P)``."""
    _check_cpu("routing_backward", s, theta_c, dist_c, g)
    B, P = s.shape
    N = theta_c.shape[0]
    KC = max(theta_c.shape[1], dist_c.shape[1])
    theta_c = torch.nn.functional.pad(theta_c, (0, KC - theta_c.shape[1])).contiguous()
    dist_c = torch.nn.functional.pad(dist_c, (0, KC - dist_c.shape[1])).contiguous()
    s, g = s.contiguous(), g.contiguous()
    if tuple(g.shape) != (4, N, B, P):
        raise ValueError(f"native routing_backward: g {tuple(g.shape)} is not (4, {N}, {B}, {P})")
    gs = torch.empty(B, P, dtype=s.dtype)
    _lib("routing_backward", _TYPES[s.dtype])(B, P, N, KC, s.data_ptr(), theta_c.data_ptr(), dist_c.data_ptr(),
                                              g.data_ptr(), gs.data_ptr(), torch.get_num_threads())
    return gs


def pose_chain(nodes: Tensor, mids: Tensor, h: Tensor, R0: Tensor) -> tuple[Tensor, Tensor]:
    """Node poses from the strains: the fourth-order Magnus step and exact SE(3) exponential of
    every segment (:func:`tdcr_torch.robot._fused.inductor.segment_exp`) chained from ``g_0 = (R0, 0)``
    (:func:`tdcr_torch.robot.lie.compose_chain`), in one C pass. No autograd graph.

    Args:
        nodes: strains at the nodes ``(6, K+1, B)``; any strides with the batch index contiguous.
        mids: strains at the segment midpoints ``(6, K, B)``, likewise.
        h: segment length ``(B,)`` or ``(1,)`` (m).
        R0: base rotation ``(B, 3, 3)`` (a batch stride of 0, e.g. an expanded identity, is kept).

    Returns:
        rotations ``(B, K+1, 3, 3)`` and positions ``(B, K+1, 3)`` (``positions[:, 0] = 0``).
    """
    _check_cpu("pose_chain", nodes, mids, h, R0)
    _, S, B = nodes.shape
    K = S - 1
    if tuple(mids.shape) != (6, K, B) or tuple(R0.shape) != (B, 3, 3) or h.numel() not in (1, B) or nodes.shape[0] != 6:
        raise ValueError(f"native pose_chain: shapes nodes {tuple(nodes.shape)}, mids {tuple(mids.shape)}, "
                         f"h {tuple(h.shape)}, R0 {tuple(R0.shape)} do not match (6, K+1, B), (6, K, B), (B|1,), (B, 3, 3)")
    nodes, mids = _batch_last(nodes, B), _batch_last(mids, B)
    h = h.reshape(-1).contiguous()
    if R0.stride()[1:] != (3, 1) or (B > 1 and R0.stride(0) not in (0, 9)):
        R0 = R0.contiguous()
    dt = nodes.dtype
    Rs = torch.empty(B, S, 3, 3, dtype=dt)
    ps = torch.empty(B, S, 3, dtype=dt)
    _lib("pose_chain", _TYPES[dt])(B, K, nodes.data_ptr(), nodes.stride(0), nodes.stride(1), mids.data_ptr(),
                                   mids.stride(0), mids.stride(1), h.data_ptr(), 1 if h.numel() > 1 else 0,
                                   R0.data_ptr(), R0.stride(0) if B > 1 else 9, Rs.data_ptr(), ps.data_ptr(),
                                   torch.get_num_threads())
    return Rs, ps


def _fk_outputs(B: int, S: int, N: int, insertion: bool, dt: torch.dtype) -> list:
    """The one-call forward's output arrays for ``B`` configurations, ``S`` nodes, ``N``
    tendons: rotations, positions, node strains, tendon lengths, backbone length, last
    correction, convergence and (with insertion, else ``None``) the nodes' ``s`` and ``σ``."""
    ins = [torch.empty(B, S, dtype=dt), torch.empty(B, S, dtype=dt)] if insertion else [None, None]
    return [torch.empty(B, S, 3, 3, dtype=dt), torch.empty(B, S, 3, dtype=dt), torch.empty(B, S, 6, dtype=dt),
            torch.empty(B, N, dtype=dt), torch.empty(B, dtype=dt), torch.empty(B, dtype=dt),
            torch.empty(B, dtype=torch.bool)] + ins


def _lm_inputs(x: Tensor, q: Tensor, start, lo: Tensor, hi: Tensor) -> tuple:
    """The native LM solves' float64 contiguous inputs: the targets, a copy of ``q`` (the
    solutions are written into it), the start's tip and Jacobian (copies, or empty arrays to be
    computed) and the bounds."""
    dt, B, n = torch.float64, q.shape[0], q.shape[-1]
    qo = q.to(dt).contiguous().clone()
    if start is None:
        tip, J = torch.empty(B, 3, dtype=dt), torch.empty(B, 3, n, dtype=dt)
    else:
        tip, J = start[0].to(dt).contiguous().clone(), start[1].to(dt).contiguous().clone()
    return x.to(dt).contiguous(), qo, tip, J, lo.to(dt).contiguous(), hi.to(dt).contiguous()


def fk_forward(q: Tensor, layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, tol: float,
               max_iter: int, nthreads: int, jacobian: bool = False, save: bool = False) -> tuple:
    """The FK forward of configurations ``q (B, n_q)`` in one C call
    (``csrc/fk.c``), from the robot's plan (``layout`` int64 and ``consts``, built by
    ``TendonRobot._fused_plan`` for ``n_nodes`` nodes), on up to ``nthreads`` threads.

    Returns rotations ``(B, S, 3, 3)``, positions ``(B, S, 3)``, node strains ``(B, S, 6)``,
    tendon lengths ``(B, N)``, backbone length ``(B,)``, the last relative Newton correction
    ``(B,)`` (largest over the segments), whether it is at most ``10 tol`` ``(B,)`` (bool), with
    ``insertion`` the nodes' exposed and material arc lengths ``(B, S)`` each (else ``None``),
    the most Newton iterations (an ``int``) and with ``jacobian`` the tip Jacobian by forward
    sensitivities ``(B, 3, n_q)`` (:func:`tdcr_torch.robot.sensitivity.tip_jacobian_sensitivity`;
    else ``None``), and with ``save`` the strains at the solve points ``(B, Σ P_k, 6)`` (each
    block of 16 configurations' rows in the C work layout) that :func:`fk_backward` reads (else
    ``None``). No autograd graph."""
    dt = q.dtype
    B, S, N = q.shape[0], n_nodes, n_tendons
    if q.device.type != "cpu" or dt not in _TYPES or consts.dtype != dt:
        raise ValueError(f"native fk_forward: needs float32/float64 CPU configurations and constants of one dtype, "
                         f"got {q.dtype} on {q.device} and {consts.dtype}")
    q = q.contiguous()
    Rs, ps, xo, lengths, bb, step, conv, s_out, sig_out = _fk_outputs(B, S, N, insertion, dt)
    J = torch.empty(B, 3, q.shape[1], dtype=dt) if jacobian else None
    xs = torch.empty(B, int(layout[_L_SP]), 6, dtype=dt) if save else None
    iters = _lib("fk_forward", _TYPES[dt], N)(
        B, q.data_ptr(), layout.data_ptr(), consts.data_ptr(), tol, max_iter, Rs.data_ptr(), ps.data_ptr(),
        xo.data_ptr(), lengths.data_ptr(), bb.data_ptr(), step.data_ptr(), conv.data_ptr(),
        s_out.data_ptr() if insertion else None, sig_out.data_ptr() if insertion else None,
        J.data_ptr() if jacobian else None, xs.data_ptr() if save else None, nthreads)
    if iters < 0:
        raise MemoryError("native fk_forward: could not allocate its work arrays")
    return Rs, ps, xo, lengths, bb, step, conv, s_out, sig_out, iters, J, xs


_L_SP = 13  # the layout header's entry with the rows saved for the backward (csrc/fk.c: L_SP)


def fk_backward(q: Tensor, layout: Tensor, consts: Tensor, xs: Tensor, Rs: Tensor, ps: Tensor, gR: Tensor | None,
                gp: Tensor | None, gx: Tensor | None, glen: Tensor | None, gbb: Tensor | None,
                gs: Tensor | None, gsig: Tensor | None, nthreads: int, gtip: Tensor | None = None) -> Tensor:
    """Backward of :func:`fk_forward` in one C call (``csrc/fk.c``): from the forward's
    ``q (B, n_q)``, saved solve-point strains ``xs``, rotations ``Rs``, positions ``ps`` and the
    cotangents of rotations ``(B, S, 3, 3)``, positions ``(B, S, 3)``, node strains ``(B, S, 6)``,
    tendon lengths ``(B, N)``, backbone length ``(B,)`` and (with insertion) the nodes' ``s``,
    ``σ`` ``(B, S)`` and the tip's own ``(B, 3)`` (added to the last node's; ``None``: zero), the
    cotangent of ``q`` ``(B, n_q)``."""
    dt = q.dtype
    q = q.contiguous()
    args = [t if t is None or t.numel() == 0 else t.contiguous() for t in (gR, gp, gx, glen, gbb, gs, gsig, gtip)]
    gq = torch.empty_like(q)
    rc = _lib("fk_backward", _TYPES[dt], int(layout[0]))(
        q.shape[0], q.data_ptr(), layout.data_ptr(), consts.data_ptr(), xs.data_ptr(), Rs.data_ptr(), ps.data_ptr(),
        *(None if t is None or t.numel() == 0 else t.data_ptr() for t in args), gq.data_ptr(), nthreads)
    if rc < 0:
        raise MemoryError("native fk_backward: could not allocate its work arrays")
    return gq


def lm_one(layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, fk_tol: float,
           fk_max_iter: int, x: Tensor, q: Tensor, start: tuple[Tensor, Tensor] | None, lo: Tensor, hi: Tensor,
           rotation: bool, tol: float, max_iter: int, lam0: float) -> tuple | None:
    """One target's LM solve in one C call (``csrc/lm.c``): the iteration of
    :func:`tdcr_torch.robot.ik._lm_one` with its host step :func:`tdcr_torch.robot.ik._lm_step_host`
    (the same operations in the same order, float64), every trial's FK and tip Jacobian from
    ``fk.c``. ``x (1, 3)``, ``q (1, n_q)`` float64 CPU; ``start``: ``(tip (1, 3), J (1, 3, n_q))``
    at ``q`` or ``None`` (then computed); ``lo, hi (n_q,)`` the bounds.

    Returns ``q (1, n_q)``, ``tip (1, 3)``, ``J (1, 3, n_q)`` at the solution, ``err (1,)``,
    ``iters (1,)`` (trials) and the FK outputs at the solution as :func:`fk_forward` orders them
    (rotations to ``sig_out`` with a batch of one, then the most Newton iterations), or ``None``
    for them where a start was given and no trial was accepted; ``None`` in all where a step's
    system was exactly singular (the caller's own loop then takes the tensor step, which reports
    it) or ``n_q`` exceeds the kernel's 16."""
    S, N = n_nodes, n_tendons
    dt = torch.float64
    size = 20 * S + N + 2
    sets = torch.empty(2, size, dtype=dt)
    conv = torch.empty(2, dtype=torch.bool)
    its = torch.zeros(2, dtype=torch.int64)
    x, qo, tip, J, lo, hi = _lm_inputs(x, q, start, lo, hi)
    err = torch.empty(1, dtype=dt)
    iters = torch.empty(1, dtype=torch.int64)
    at = _lib("lm_one", "double", N)(
        layout.data_ptr(), consts.data_ptr(), float(fk_tol), int(fk_max_iter), x.data_ptr(), qo.data_ptr(),
        tip.data_ptr(), J.data_ptr(), int(start is not None), lo.data_ptr(), hi.data_ptr(), int(rotation), float(tol),
        int(max_iter), float(lam0), sets[0].data_ptr(), sets[1].data_ptr(), conv[0:].data_ptr(), conv[1:].data_ptr(),
        its[0:].data_ptr(), its[1:].data_ptr(), err.data_ptr(), iters.data_ptr())
    if at == -2:
        raise MemoryError("native lm_one: could not allocate its work arrays")
    if at < 0:
        return None
    fk = None
    if at < 2:
        v = sets[at]
        o = [9 * S, 3 * S, 6 * S, N, 1, 1, S, S]
        Rs, ps, xo, lengths, bb, step, s_out, sig_out = v.split(o)
        fk = (Rs.view(1, S, 3, 3), ps.view(1, S, 3), xo.view(1, S, 6), lengths.view(1, N), bb, step, conv[at:at + 1],
              s_out.view(1, S) if insertion else None, sig_out.view(1, S) if insertion else None, int(its[at]))
    return qo, tip, J, err, iters, fk


def lm_batch(layout: Tensor, consts: Tensor, n_tendons: int, n_nodes: int, insertion: bool, fk_tol: float,
             fk_max_iter: int, x: Tensor, q: Tensor, start: tuple[Tensor, Tensor] | None, lo: Tensor, hi: Tensor,
             rotation: bool, tol: float, max_iter: int, lam0: float, keep: bool, nthreads: int) -> tuple | None:
    """A batch of targets' LM solves in one C call (``csrc/lm.c``, ``tdcr_lm_batch``): the
    lockstep loop of :func:`tdcr_torch.robot.ik._lm`, each row's step the host step of
    :func:`lm_one` with its own damping, each iteration's trials (the rows still active, in batch
    order) one :func:`fk_forward` call with the tip Jacobian on up to ``nthreads`` threads.
    ``x (B, 3)``, ``q (B, n_q)`` float64 CPU; ``start``: ``(tip (B, 3), J (B, 3, n_q))`` at ``q``
    or ``None`` (then computed); ``lo, hi (n_q,)`` the bounds.

    Returns ``q (B, n_q)``, ``tip (B, 3)``, ``J (B, 3, n_q)`` at the solutions (the Jacobian of
    every accepted trial is kept), ``err (B,)``, ``iters (B,)`` (trials per row) and, with
    ``keep``, the FK outputs at the solutions as :func:`fk_forward` orders them (rotations to
    ``sig_out``, then the most Newton iterations), else ``None``; ``None`` in all where a step's
    system was exactly singular or ``n_q`` exceeds the kernel's 16 (the caller runs its own
    loop)."""
    S, N, B = n_nodes, n_tendons, q.shape[0]
    dt = torch.float64
    x, qo, tip, J, lo, hi = _lm_inputs(x, q, start, lo, hi)
    err, iters = torch.empty(B, dtype=dt), torch.empty(B, dtype=torch.int64)
    fk = _fk_outputs(B, S, N, insertion, dt) if keep else [None] * 9
    rc = _lib("lm_batch", "double", N)(
        layout.data_ptr(), consts.data_ptr(), float(fk_tol), int(fk_max_iter), B, x.data_ptr(), qo.data_ptr(),
        tip.data_ptr(), J.data_ptr(), int(start is not None), lo.data_ptr(), hi.data_ptr(), int(rotation), float(tol),
        int(max_iter), float(lam0), int(keep), *(None if t is None else t.data_ptr() for t in fk), err.data_ptr(),
        iters.data_ptr(), int(nthreads))
    if rc == -2:
        raise MemoryError("native lm_batch: could not allocate its work arrays")
    if rc < 0:
        return None
    return qo, tip, J, err, iters, (fk + [int(rc)] if keep else None)
