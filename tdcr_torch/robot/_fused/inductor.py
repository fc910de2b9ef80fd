"""Fused kernels of the FK hot path, for ``torch.compile``.

The eager FK (:mod:`tdcr_torch.robot.statics`, :mod:`tdcr_torch.robot.lie`) is written with few,
large tensor ops; on a CPU its cost is per-op overhead and memory traffic, not arithmetic. The
functions here compute the same quantities as plain scalar arithmetic on ``(B, P)`` tensors (the
tendon sum and the 6×6 LDLᵀ solve unrolled in Python), which is slow in eager mode but which
TorchInductor fuses into vectorized loops over the points: the ``"inductor"`` backend
(:class:`tdcr_torch.robot.backends.InductorBackend`, ``TendonRobot(..., backend="inductor")``, any
device with a TorchInductor toolchain).

They run without an autograd graph (the Newton iterations of the ``"implicit"`` gradient mode and
gradient-free FK); gradients always come from the eager path, so compiled and eager FK have the
same derivatives. Tests check the compiled kernels against the eager ones.

* :func:`newton_step` — one Newton step of the local equilibrium (same equations as
  :func:`tdcr_torch.robot.statics.strain_residual`), solved by an unrolled ``LDLᵀ``
  factorization of the symmetric positive definite Jacobian.
* :func:`strain_tangents` — ``∂x/∂τ`` at a solution (for the sensitivity tip Jacobian of
  :mod:`tdcr_torch.robot.sensitivity`).
* :func:`tendon_speeds` — the integrands of the tendon and backbone lengths.
* :func:`segment_exp` — fourth-order Magnus step and exact SE(3) exponential of every segment
  (:func:`tdcr_torch.robot.lie.magnus4_simpson`, ``se3_exp``); :func:`pose_chain` chains them
  with :func:`tdcr_torch.robot.lie.compose_chain` (left eager: a compiled chain was no faster).
* :func:`compiled` — the compiled versions (built once per process; ``dynamic=True``, so batch
  size and point count do not trigger recompiles).

Layout: structure of arrays, ``(components, B, points)`` (``(components, segments, B)`` for the
segments), so that every load in the compiled loop is contiguous.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from ..lie import _exp_coeffs, compose_chain
from ..routing import routing_soa  # noqa: F401  (re-exported: the layout of every kernel here)

__all__ = ["compile_available", "compiled"]

# upper-triangle entries (i, j), i <= j, of the 6x6 strain Jacobian
_UPPER = [(i, j) for i in range(6) for j in range(i, 6)]


def _gg_entries(rx: Tensor, ry: Tensor) -> dict:
    """Non-zero upper entries of ``G Gᵀ``, ``G = [I; r̂]``, ``r = (rx, ry, 0)``."""
    return {
        (0, 0): 1.0, (1, 1): 1.0, (2, 2): 1.0,
        (0, 5): -ry, (1, 5): rx, (2, 3): ry, (2, 4): -rx,
        (3, 3): ry * ry, (4, 4): rx * rx, (5, 5): rx * rx + ry * ry, (3, 4): -rx * ry,
    }


def _ldl_factor6(J: dict) -> tuple[dict, list]:
    """``LDLᵀ`` factors of a symmetric positive definite 6×6 ``J`` given by its upper entries
    (no square roots): unit lower ``L`` (strict entries) and ``1/d``."""
    L, d, inv = {}, [None] * 6, [None] * 6
    for j in range(6):
        s = J[j, j]
        for k in range(j):
            s = s - L[j, k] * L[j, k] * d[k]
        d[j] = s
        inv[j] = 1.0 / s
        for i in range(j + 1, 6):
            s = J[j, i]
            for k in range(j):
                s = s - L[i, k] * L[j, k] * d[k]
            L[i, j] = s * inv[j]
    return L, inv


def _ldl_apply6(L: dict, inv: list, F: list) -> list:
    """``J⁻¹ F`` from the factors of :func:`_ldl_factor6`."""
    y = [None] * 6
    for i in range(6):
        s = F[i]
        for k in range(i):
            s = s - L[i, k] * y[k]
        y[i] = s
    out = [None] * 6
    for i in reversed(range(6)):
        s = y[i] * inv[i]
        for k in range(i + 1, 6):
            s = s - L[k, i] * out[k]
        out[i] = s
    return out


def _assemble(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
              kse: Tensor, kbt: Tensor) -> tuple[list, dict, list]:
    """Residual ``F`` (6 components), Jacobian upper entries ``J`` and, per tendon, the
    residual's derivative with respect to its tension, ``∂F/∂τ_n = y_n = [t_n; r_n × t_n]``.
    Shapes as in :func:`newton_step`."""
    vx, vy, vz, ux, uy, uz = x.unbind(0)
    F = [kse[0] * vx, kse[1] * vy, kse[2] * (vz - 1), kbt[0] * ux, kbt[1] * uy, kbt[2] * uz]
    J: dict = {}
    ys = []
    for n in range(tau.shape[0]):
        t = tau[n]
        Rx, Ry = rx[n], ry[n]
        ax = vx - uz * Ry + rdx[n]
        ay = vy + uz * Rx + rdy[n]
        az = vz + ux * Ry - uy * Rx
        inv = torch.rsqrt(ax * ax + ay * ay + az * az)
        tx, ty, tz = ax * inv, ay * inv, az * inv
        y = (tx, ty, tz, Ry * tz, -Rx * tz, Rx * ty - Ry * tx)  # [t; r × t]
        ys.append(y)
        for k in range(6):
            F[k] = F[k] + t * y[k]
        c = t * inv
        gg = _gg_entries(Rx, Ry)
        for ij in _UPPER:
            term = -(c * y[ij[0]]) * y[ij[1]]
            if ij in gg:
                term = term + c * gg[ij]
            J[ij] = term if ij not in J else J[ij] + term
    for i, k in enumerate((kse[0], kse[1], kse[2], kbt[0], kbt[1], kbt[2])):
        J[i, i] = J[i, i] + k
    return F, J, ys


def newton_step(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
                kse: Tensor, kbt: Tensor) -> tuple[Tensor, Tensor]:
    """One Newton step for the strains, in structure-of-arrays layout (contiguous along the
    points, so the compiled loop vectorizes).

    Args:
        x: strains ``(v, u)`` as ``(6, B, P)``.
        tau: tensions ``(N, B, 1)`` (N).
        rx, ry, rdx, rdy: in-plane routing components and their arc-length derivatives,
            ``(N, B|1, P)`` (the routing has no z component).
        kse, kbt: stiffness diagonals ``(3,)``.

    Returns:
        the updated strains ``(6, B, P)`` and the correction's max-norm relative to
        ``max(1, |x|_∞)`` per batch element ``(B,)``.
    """
    F, J, _ = _assemble(x, tau, rx, ry, rdx, rdy, kse, kbt)
    dx = torch.stack(_ldl_apply6(*_ldl_factor6(J), F), 0)
    x_new = x - dx
    step = dx.abs().amax((0, 2)) / x_new.abs().amax((0, 2)).clamp_min(1.0)
    return x_new, step


def strain_tangents(x: Tensor, tau: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor,
                    kse: Tensor, kbt: Tensor) -> Tensor:
    """Sensitivity of the equilibrium strains to the tensions, ``∂x/∂τ_n = −J⁻¹ y_n`` (implicit
    function theorem at a solution ``x``). Shapes as in :func:`newton_step`; returns
    ``(N, 6, B, P)``."""
    _, J, ys = _assemble(x, tau, rx, ry, rdx, rdy, kse, kbt)
    L, inv = _ldl_factor6(J)
    return torch.stack([torch.stack(_ldl_apply6(L, inv, [-c for c in y]), 0) for y in ys], 0)


def tendon_speeds(x: Tensor, rx: Tensor, ry: Tensor, rdx: Tensor, rdy: Tensor) -> tuple[Tensor, Tensor]:
    """``|ṗ_i|`` ``(N, B, P)`` and ``|v|`` ``(B, P)`` from strains ``x (6, B, P)`` and routing
    components ``(N, B|1, P)`` (the integrands of the tendon and backbone lengths)."""
    vx, vy, vz, ux, uy, uz = x.unbind(0)
    ax = vx - uz * ry + rdx
    ay = vy + uz * rx + rdy
    az = vz + ux * ry - uy * rx
    return torch.sqrt(ax * ax + ay * ay + az * az), torch.sqrt(vx * vx + vy * vy + vz * vz)


def _exp_soa(rho: list, phi: list) -> tuple[list, list]:
    """SE(3) exponential on component lists (see :func:`tdcr_torch.robot.lie.se3_exp`)."""
    px, py, pz = phi
    theta2 = px * px + py * py + pz * pz
    A, B, C = _exp_coeffs(theta2)
    R = [[1 - B * (py * py + pz * pz), B * px * py - A * pz, B * px * pz + A * py],
         [B * px * py + A * pz, 1 - B * (px * px + pz * pz), B * py * pz - A * px],
         [B * px * pz - A * py, B * py * pz + A * px, 1 - B * (px * px + py * py)]]
    cr = _cross(phi, rho)
    ccr = _cross(phi, cr)
    t = [rho[k] + B * cr[k] + C * ccr[k] for k in range(3)]
    return R, t


def _cross(a: list, b: list) -> list:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _compose(Ra, ta, Rb, tb):
    """``(Ra, ta) ∘ (Rb, tb) = (Ra Rb, Ra tb + ta)`` on component lists."""
    R = [[Ra[i][0] * Rb[0][j] + Ra[i][1] * Rb[1][j] + Ra[i][2] * Rb[2][j] for j in range(3)] for i in range(3)]
    t = [Ra[i][0] * tb[0] + Ra[i][1] * tb[1] + Ra[i][2] * tb[2] + ta[i] for i in range(3)]
    return R, t


def segment_exp(x0: Tensor, xm: Tensor, x1: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Relative transforms of the segments: fourth-order Magnus step and exact SE(3)
    exponential (:func:`tdcr_torch.robot.lie.magnus4_simpson`, ``se3_exp``).

    Args:
        x0, xm, x1: strains ``(6, K, B)`` at the start, midpoint and end of the ``K`` segments
            (batch last: contiguous loads in the chain below).
        h: segment length ``(1, B|1)`` (m).

    Returns:
        rotations ``(9, K, B)`` (row-major entries) and translations ``(3, K, B)``.
    """
    a, m, b = x0.unbind(0), xm.unbind(0), x1.unbind(0)
    w = h / 6
    c = h * h / 12
    mean = [(a[k] + 4 * m[k] + b[k]) * w for k in range(6)]
    # [ξ0, ξ1] = (u0 × v1 − u1 × v0, u0 × u1)
    c1 = _cross(a[3:], b[:3])
    c2 = _cross(b[3:], a[:3])
    c3 = _cross(a[3:], b[3:])
    rho = [mean[k] + c * (c1[k] - c2[k]) for k in range(3)]
    phi = [mean[3 + k] + c * c3[k] for k in range(3)]
    R, t = _exp_soa(rho, phi)
    return torch.stack([R[i][j] for i in range(3) for j in range(3)], 0), torch.stack(t, 0)


def pose_chain(x0: Tensor, xm: Tensor, x1: Tensor, h: Tensor, R0: Tensor, exp_fn=segment_exp) -> tuple[Tensor, Tensor]:
    """Node poses from the strains ``(6, K, B)`` at the segments' start, midpoint and end:
    ``exp_fn`` (:func:`segment_exp` or its compiled form), then
    :func:`tdcr_torch.robot.lie.compose_chain` (a short sequential loop over the segments is
    already cheap in eager mode). ``h (1, B|1)``: segment length; ``R0 (B, 3, 3)``: base frame.

    Returns rotations ``(B, K+1, 3, 3)`` and positions ``(B, K+1, 3)`` of the nodes.
    """
    R, t = exp_fn(x0, xm, x1, h)
    K, B = t.shape[1], t.shape[2]
    return compose_chain(R0, R.permute(2, 1, 0).reshape(B, K, 3, 3), t.permute(2, 1, 0))


@functools.lru_cache(maxsize=None)
def compile_available(device_type: str = "cpu") -> bool:
    """Whether TorchInductor can build kernels for ``device_type`` here: a C++ compiler for the
    CPU, triton for CUDA (only the CPU kernels have been measured)."""
    import importlib.util
    import shutil

    if device_type == "cuda":
        return importlib.util.find_spec("triton") is not None
    return any(shutil.which(c) for c in ("g++", "c++", "clang++"))


# Inductor options (measured on the CPU): ``cpp.dynamic_threads`` always emits the OpenMP
# region (otherwise the parallel/serial choice follows the first call's sizes, and a kernel first
# compiled for a small batch, then cached on disk, ran single-threaded at every batch size);
# a larger ``max_fusion_size`` keeps the Newton step in fewer loops (−15 % time).
_OPTIONS = {"cpp.dynamic_threads": True, "max_fusion_size": 1 << 16}


@functools.lru_cache(maxsize=None)
def compiled(name: str):
    """The ``torch.compile``'d kernel ``name`` (``"newton_step"``, ``"tendon_speeds"``, ``"segment_exp"``).

    Built lazily on first use; the first FK calls per dtype compile (TorchInductor's on-disk cache
    makes later processes faster; times in the README)."""
    fn = {"newton_step": newton_step, "strain_tangents": strain_tangents, "tendon_speeds": tendon_speeds,
          "segment_exp": segment_exp}[name]
    kernel = torch.compile(fn, dynamic=True, fullgraph=True, options=_OPTIONS)

    @functools.wraps(fn)
    def run(*args):
        # one compiled variant per tendon count, dtype and routing layout (shared or per
        # configuration): a process with a few robots needs more than dynamo's default 8. Set
        # for the call and restored (6 µs; config.patch costs 160 µs a call).
        cfg = torch._dynamo.config
        old = cfg.recompile_limit
        cfg.recompile_limit = max(old, _RECOMPILE_LIMIT)
        try:
            return kernel(*args)
        finally:
            cfg.recompile_limit = old

    return run


_RECOMPILE_LIMIT = 64
