"""Small SO(3)/SE(3) helpers, batch-first: vectors ``(..., 3)``, rotations ``(..., 3, 3)``.

Twists are ``ξ = (v, u)``: linear part first, angular part second, matching the Cosserat strains
``(v, u)`` of a rod (``p' = R v``, ``R' = R û``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["wrap_angle", "hat", "rot_z", "so3_exp", "se3_exp", "twist_bracket", "magnus4_simpson", "compose_chain"]


def wrap_angle(a: Tensor) -> Tensor:
    """Angles ``a`` (rad, any shape) wrapped into ``[−π, π)``: the one wrap every configuration
    difference, interpolation and projection of ``β`` uses."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def hat(w: Tensor) -> Tensor:
    """Skew matrix ``ŵ`` with ``ŵ x = w × x``. ``(..., 3) -> (..., 3, 3)``."""
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        (torch.stack((z, -wz, wy), -1), torch.stack((wz, z, -wx), -1), torch.stack((-wy, wx, z), -1)), -2
    )


def rot_z(beta: Tensor) -> Tensor:
    """Rotation about z by ``beta`` (rad). ``(...) -> (..., 3, 3)``."""
    c, s = torch.cos(beta), torch.sin(beta)
    z, o = torch.zeros_like(beta), torch.ones_like(beta)
    return torch.stack((torch.stack((c, -s, z), -1), torch.stack((s, c, z), -1), torch.stack((z, z, o), -1)), -2)


def _exp_coeffs(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``A = sin θ/θ``, ``B = (1 − cos θ)/θ²``, ``C = (θ − sin θ)/θ³`` with a series near 0.

    Safe for autograd at ``θ = 0`` (no NaN gradients).
    """
    small = theta2 < 1e-4
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    s, c = torch.sin(t), torch.cos(t)
    A = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, s / t)
    B = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - c) / t2)
    C = torch.where(small, 1.0 / 6 - theta2 / 120 + theta2**2 / 5040, (t - s) / (t2 * t))
    return A, B, C


def so3_exp(phi: Tensor) -> Tensor:
    """Rodrigues' formula. ``(..., 3) -> (..., 3, 3)``."""
    theta2 = (phi * phi).sum(-1)
    A, B, _ = _exp_coeffs(theta2)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return (1 - B * theta2)[..., None, None] * eye + A[..., None, None] * hat(phi) + B[..., None, None] * (
        phi[..., :, None] * phi[..., None, :]
    )


def se3_exp(rho: Tensor, phi: Tensor) -> tuple[Tensor, Tensor]:
    """Exponential of the twist ``(ρ, φ)``: returns ``(R, t)`` with ``R = exp(φ̂)``, ``t = V ρ``.

    Shapes: ``(..., 3), (..., 3) -> (..., 3, 3), (..., 3)``.
    """
    theta2 = (phi * phi).sum(-1)
    A, B, C = _exp_coeffs(theta2)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    R = (1 - B * theta2)[..., None, None] * eye + A[..., None, None] * hat(phi) + B[..., None, None] * (
        phi[..., :, None] * phi[..., None, :]
    )
    pxr = torch.linalg.cross(phi, rho)
    t = rho + B[..., None] * pxr + C[..., None] * torch.linalg.cross(phi, pxr)
    return R, t


def twist_bracket(v1: Tensor, u1: Tensor, v2: Tensor, u2: Tensor) -> tuple[Tensor, Tensor]:
    """Matrix commutator ``[ξ̂1, ξ̂2]`` of two se(3) twists, as a twist ``(u1×v2 − u2×v1, u1×u2)``."""
    return torch.linalg.cross(u1, v2) - torch.linalg.cross(u2, v1), torch.linalg.cross(u1, u2)


def magnus4_simpson(x0: Tensor, xm: Tensor, x1: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Fourth-order Magnus step for ``g' = g ξ̂(s)`` over one segment of length ``h``.

    ``x0, xm, x1``: twists ``(v, u)`` stacked as ``(..., 6)`` at the segment's start, midpoint and
    end; ``h``: ``(...)``. Returns ``Ω = (ρ, φ)`` with ``g(s + h) = g(s) exp(Ω̂)``:

        Ω = h/6 (ξ0 + 4 ξm + ξ1) + h²/12 [ξ0, ξ1]

    (Simpson quadrature for the first Magnus term, the two-point form of the second; the sign is
    the one for right multiplication). Exact for constant strain.
    """
    hh = h[..., None]
    mean = (x0 + 4 * xm + x1) * (hh / 6)
    bv, bu = twist_bracket(x0[..., :3], x0[..., 3:], x1[..., :3], x1[..., 3:])
    c = hh * hh / 12
    return mean[..., :3] + c * bv, mean[..., 3:] + c * bu


def compose_chain(R0: Tensor, R: Tensor, t: Tensor, scan_below: int = 64) -> tuple[Tensor, Tensor]:
    """Poses along a chain of relative transforms: ``g_k = g_0 T_1 ⋯ T_k`` with ``g_0 = (R0, 0)``.

    Args:
        R0: base rotation ``(B, 3, 3)``.
        R, t: relative rotations ``(B, K, 3, 3)`` and translations ``(B, K, 3)``.
        scan_below: batches smaller than this use a log-depth parallel prefix product (few,
            larger ops: good for latency); larger ones a sequential loop (least memory traffic).

    Returns:
        rotations ``(B, K+1, 3, 3)`` and positions ``(B, K+1, 3)`` (``positions[:, 0] = 0``).
    """
    B, K = t.shape[:2]
    if B < scan_below and K > 1:
        T = torch.zeros(B, K, 4, 4, dtype=t.dtype, device=t.device)
        T[..., :3, :3] = R
        T[..., :3, 3] = t
        T[..., 3, 3] = 1
        d = 1
        while d < K:  # Hillis–Steele inclusive scan
            T = torch.cat((T[:, :d], T[:, :-d] @ T[:, d:]), 1)
            d *= 2
        Rc = R0[:, None] @ T[..., :3, :3]
        pc = (R0[:, None] @ T[..., :3, 3:])[..., 0]
        zero = torch.zeros(B, 1, 3, dtype=t.dtype, device=t.device)
        return torch.cat((R0[:, None], Rc), 1), torch.cat((zero, pc), 1)
    Rs = torch.empty(B, K + 1, 3, 3, dtype=t.dtype, device=t.device)
    ps = torch.empty(B, K + 1, 3, dtype=t.dtype, device=t.device)
    if torch.is_grad_enabled() and (R0.requires_grad or R.requires_grad or t.requires_grad):
        Rk = R0
        p = torch.zeros(B, 3, dtype=t.dtype, device=t.device)
        Rl, pl = [Rk], [p]
        for j in range(K):
            p = p + (Rk @ t[:, j, :, None])[..., 0]
            Rk = Rk @ R[:, j]
            Rl.append(Rk)
            pl.append(p)
        return torch.stack(Rl, 1), torch.stack(pl, 1)
    # no graph: write in place (no list of intermediates, no final stack)
    Rs[:, 0] = R0
    ps[:, 0] = 0
    for j in range(K):
        torch.baddbmm(ps[:, j, :, None], Rs[:, j], t[:, j, :, None], out=ps[:, j + 1, :, None])
        torch.bmm(Rs[:, j], R[:, j], out=Rs[:, j + 1])
    return Rs, ps
