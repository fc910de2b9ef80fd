"""Local equilibrium of a tendon-loaded Cosserat rod (Rucker & Webster 2011, no external load).

With no external load, the internal force and moment at every cross-section balance the tendon
tensions pulling back towards the base. In the body frame, with strains ``x = (v, u)``:

    K_se (v − e3) = −Σ τ_i t_i,        K_bt u = −Σ τ_i r_i × t_i,
    t_i = ṗ_i / |ṗ_i|,                  ṗ_i = v + u × r_i + ṙ_i

(``t_i`` is the unit tangent of tendon ``i`` in the body frame). These six equations hold at each
arc length independently, so the strains of all nodes are found at once by Newton's method. The
Jacobian is symmetric positive definite:

    J = K + Σ_i G_i W_i G_iᵀ,    G_i = [I; r̂_i],    W_i = τ_i/|ṗ_i| (I − t_i t_iᵀ).

Gradients (``grad_mode``):

* ``"implicit"`` (default): the Newton iterations run without a graph; one last Newton step at the
  solution carries the graph, which gives exactly the implicit-function-theorem derivative
  ``dx/dθ = −J⁻¹ ∂F/∂θ`` (first derivatives only).
* ``"unroll"``: every Newton iteration is recorded, so higher derivatives (for example the
  derivative of a Jacobian used inside an unrolled IK) are exact to solver tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .modes import GradMode

__all__ = ["StrainSolution", "tendon_tangents", "solve_strains", "strain_residual", "strain_jacobian", "strain_tangents",
           "linear_strain_guess", "linear_strain_guess_soa"]


@dataclass
class StrainSolution:
    """Strains ``x = (v, u)`` of shape ``(..., P, 6)``; ``step`` is the last Newton correction's
    max-norm per batch element relative to ``max(1, |x|_∞)`` ``(...)``; ``iterations`` is the
    number of Newton iterations taken."""

    x: Tensor
    step: Tensor
    iterations: int


def tendon_tangents(x: Tensor, r: Tensor, rd: Tensor) -> tuple[Tensor, Tensor]:
    """``ṗ_i`` magnitude and unit tangent. ``x (..., P, 6)``, ``r, rd (..., P, N, 3)``."""
    v = x[..., None, :3]
    u = x[..., None, 3:]
    ub, rb = torch.broadcast_tensors(u, r)
    a = v + torch.linalg.cross(ub, rb) + rd
    na = torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    return na, a / na


def strain_residual(x: Tensor, tau: Tensor, r: Tensor, rd: Tensor, kse: Tensor, kbt: Tensor) -> Tensor:
    """Equilibrium residual ``F(x)`` of shape ``(..., P, 6)`` (N and N m).

    ``tau``: ``(..., N)`` tensions broadcast over the ``P`` points; ``kse, kbt``: ``(3,)``.
    """
    _, t = tendon_tangents(x, r, rd)
    f = tau[..., None, :, None] * t
    e3 = torch.zeros(3, dtype=x.dtype, device=x.device)
    e3[2] = 1
    Fv = kse * (x[..., :3] - e3) + f.sum(-2)
    Fu = kbt * x[..., 3:] + torch.linalg.cross(*torch.broadcast_tensors(r, f)).sum(-2)
    return torch.cat((Fv, Fu), -1)


def _residual_and_jacobian(x, tau, r, rd, kse, kbt, jacobian: bool = True):
    """Residual ``F (..., P, 6)``, Jacobian ``J (..., P, 6, 6)`` (``None`` unless ``jacobian``)
    and ``|ṗ_i| (..., P, N, 1)``.

    Written component-wise (structure of arrays over ``(..., P, N)``) using ``r_z = ṙ_z = 0``
    (routing lies in the cross-section plane); ``J = K + Σ_i c_i (G_i G_iᵀ − y_i y_iᵀ)`` with
    ``c_i = τ_i/|ṗ_i|``, ``y_i = [t_i; r_i × t_i]``.
    """
    rx, ry = r[..., 0], r[..., 1]
    rdx, rdy = rd[..., 0], rd[..., 1]
    vx, vy, vz, ux, uy, uz = (c[..., None] for c in x.unbind(-1))
    ax = vx - uz * ry + rdx
    ay = vy + uz * rx + rdy
    az = vz + ux * ry - uy * rx
    na = torch.sqrt(ax * ax + ay * ay + az * az)
    inv = 1.0 / na
    tx, ty, tz = ax * inv, ay * inv, az * inv
    tb = tau[..., None, :]
    c = tb * inv
    # forces and moments (body frame)
    fx, fy, fz = tb * tx, tb * ty, tb * tz
    wx, wy, wz = ry * tz, -rx * tz, rx * ty - ry * tx  # w = r × t
    Fv = torch.stack(((x[..., 0]) * kse[0] + fx.sum(-1), x[..., 1] * kse[1] + fy.sum(-1),
                      (x[..., 2] - 1) * kse[2] + fz.sum(-1)), -1)
    Fu = torch.stack((x[..., 3] * kbt[0] + (tb * wx).sum(-1), x[..., 4] * kbt[1] + (tb * wy).sum(-1),
                      x[..., 5] * kbt[2] + (tb * wz).sum(-1)), -1)
    F = torch.cat((Fv, Fu), -1)
    if not jacobian:
        return F, None, na[..., None]
    ctx, cty, ctz = c * tx, c * ty, c * tz
    cwx, cwy, cwz = c * wx, c * wy, c * wz
    sc = c.sum(-1)
    scrx, scry = (c * rx).sum(-1), (c * ry).sum(-1)
    crx2, cry2, crxy = (c * rx * rx).sum(-1), (c * ry * ry).sum(-1), (c * rx * ry).sum(-1)
    S = lambda a, b: (a * b).sum(-1)  # noqa: E731
    Axx = kse[0] + sc - S(ctx, tx)
    Ayy = kse[1] + sc - S(cty, ty)
    Azz = kse[2] + sc - S(ctz, tz)
    Axy, Axz, Ayz = -S(ctx, ty), -S(ctx, tz), -S(cty, tz)
    # B = -hat(Σ c r) - Σ c t wᵀ ;  hat((sx, sy, 0)) = [[0, 0, sy], [0, 0, -sx], [-sy, sx, 0]]
    Bxx, Bxy, Bxz = -S(ctx, wx), -S(ctx, wy), -S(ctx, wz) - scry
    Byx, Byy, Byz = -S(cty, wx), -S(cty, wy), -S(cty, wz) + scrx
    Bzx, Bzy, Bzz = -S(ctz, wx) + scry, -S(ctz, wy) - scrx, -S(ctz, wz)
    Dxx = kbt[0] + cry2 - S(cwx, wx)
    Dyy = kbt[1] + crx2 - S(cwy, wy)
    Dzz = kbt[2] + crx2 + cry2 - S(cwz, wz)
    Dxy, Dxz, Dyz = -crxy - S(cwx, wy), -S(cwx, wz), -S(cwy, wz)
    J = torch.stack((
        Axx, Axy, Axz, Bxx, Bxy, Bxz,
        Axy, Ayy, Ayz, Byx, Byy, Byz,
        Axz, Ayz, Azz, Bzx, Bzy, Bzz,
        Bxx, Byx, Bzx, Dxx, Dxy, Dxz,
        Bxy, Byy, Bzy, Dxy, Dyy, Dyz,
        Bxz, Byz, Bzz, Dxz, Dyz, Dzz,
    ), -1).reshape(*F.shape, 6)
    return F, J, na[..., None]


def strain_jacobian(x, tau, r, rd, kse, kbt) -> Tensor:
    """Analytic ``∂F/∂x`` of shape ``(..., P, 6, 6)`` (symmetric positive definite)."""
    return _residual_and_jacobian(x, tau, r, rd, kse, kbt)[1]


def strain_tangents(x: Tensor, tau: Tensor, r: Tensor, rd: Tensor, kse: Tensor, kbt: Tensor) -> Tensor:
    """Sensitivity of the equilibrium strains to the tensions at a solution ``x (..., P, 6)``:
    ``∂x/∂τ_n = −J⁻¹ ∂F/∂τ_n`` with ``∂F/∂τ_n = [t_n; r_n × t_n]`` (implicit function theorem).
    Returns ``(..., P, 6, N)``."""
    _, J, _ = _residual_and_jacobian(x, tau, r, rd, kse, kbt)
    _, t = tendon_tangents(x, r, rd)
    Y = torch.cat((t, torch.linalg.cross(*torch.broadcast_tensors(r, t))), -1)  # (..., P, N, 6)
    return -torch.linalg.solve(J, Y.transpose(-1, -2))


def linear_strain_guess(tau: Tensor, r: Tensor, kse: Tensor, kbt: Tensor) -> Tensor:
    """Strains of the linearized problem (all tendon tangents along e3). ``(..., P, 6)``."""
    tr = (r.transpose(-1, -2) @ tau[..., None, :, None])[..., 0]  # Σ τ_i r_i, (..., P, 3)
    ttot = tau.sum(-1)[..., None]  # (..., 1)
    zeros = torch.zeros_like(tr[..., 0])
    v = torch.stack((zeros, zeros, 1 - ttot.expand_as(zeros) / kse[2]), -1)
    # r × e3 = (r_y, -r_x, 0);  u = -K_bt^{-1} Σ τ r × e3
    u = torch.stack((-tr[..., 1] / kbt[0], tr[..., 0] / kbt[1], zeros), -1)
    return torch.cat((v, u), -1)


def linear_strain_guess_soa(tau: Tensor, rx: Tensor, ry: Tensor, kse: Tensor, kbt: Tensor) -> Tensor:
    """:func:`linear_strain_guess` in the kernel layout: tensions ``(B, N)``, in-plane routing
    components ``(N, B|1, P)`` -> strains ``(6, B, P)``."""
    B, P = tau.shape[0], rx.shape[-1]
    if rx.shape[1] == 1:  # routing shared by the batch: Σ τ_i r_i as one matmul
        sx, sy = tau @ rx[:, 0], tau @ ry[:, 0]
    else:
        sx, sy = torch.einsum("bn,nbp->bp", tau, rx), torch.einsum("bn,nbp->bp", tau, ry)
    xs = torch.zeros(6, B, P, dtype=tau.dtype, device=tau.device)
    xs[2] = (1 - tau.sum(-1, keepdim=True) / kse[2]).expand(B, P)
    xs[3] = sy / -kbt[0]
    xs[4] = sx / kbt[1]
    return xs


def solve_strains(
    tau: Tensor,
    r: Tensor,
    rd: Tensor,
    kse: Tensor,
    kbt: Tensor,
    *,
    tol: float | None = None,
    max_iter: int = 30,
    grad_mode: str = "implicit",
    x0: Tensor | None = None,
) -> StrainSolution:
    """Solve the local equilibrium for the strains at every point (the reference solve; the fused
    backends have their own, :mod:`tdcr_torch.robot.backends`).

    Args:
        tau: tensions ``(..., N)`` (N).
        r, rd: tendon routing and its arc-length derivative, ``(..., P, N, 3)`` (broadcastable
            against the batch of ``tau``).
        kse, kbt: stiffness diagonals ``(3,)``.
        tol: stop when the Newton correction's max-norm is below ``tol · max(1, |x|_∞)``
            (relative for strongly bent robots; default 1e-12 in
            float64, 1e-5 in float32).
        max_iter: iteration limit.
        grad_mode: ``"implicit"`` or ``"unroll"`` (see module docstring and
            :class:`~tdcr_torch.robot.modes.GradMode`).
        x0: optional warm start ``(..., P, 6)``.
    """
    grad_mode = GradMode.resolve(grad_mode, "grad_mode")
    if tol is None:
        tol = 1e-12 if tau.dtype == torch.float64 else 1e-5
    needs_graph = torch.is_grad_enabled() and (tau.requires_grad or r.requires_grad or rd.requires_grad)
    record = needs_graph and grad_mode is GradMode.UNROLL
    with torch.set_grad_enabled(record):
        x = x0 if x0 is not None else linear_strain_guess(tau, r, kse, kbt)
        it = 0
        step = torch.full(tau.shape[:-1], float("inf"), dtype=tau.dtype, device=tau.device)
        lu = None
        prev = float("inf")
        while it < max_iter:
            # Newton for the first two iterations; after that a chord step reusing the last LU
            # factors (error ~1e-6 by then, so one chord step contracts like a Newton step),
            # refreshed whenever a chord step contracts by less than 10x.
            chord = lu is not None and it >= 2
            F, J, na = _residual_and_jacobian(x, tau, r, rd, kse, kbt, jacobian=not chord)
            if not chord:
                lu = torch.linalg.lu_factor(J)
            dx = torch.linalg.lu_solve(*lu, F[..., None])[..., 0]
            x = x - dx
            it += 1
            step = dx.detach().abs().amax((-1, -2)) / x.detach().abs().amax((-1, -2)).clamp_min(1.0)
            cur = float(step.max())
            if cur < tol:
                break
            if chord and cur > 0.1 * prev:
                lu = None
            prev = cur
    if needs_graph and not record:
        # One Newton step at the solution with the graph: the IFT derivative.
        x = x.detach()
        F, J, na = _residual_and_jacobian(x, tau, r, rd, kse, kbt)
        x = x - torch.linalg.solve(J.detach(), F[..., None])[..., 0]
    return StrainSolution(x=x, step=step, iterations=it)
