"""Tendon routing ``r_i(σ) = D_i(σ)·[sin θ_i(σ), cos θ_i(σ), 0]`` and its arc-length derivatives."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["poly_coeffs", "eval_poly", "routing", "routing_soa", "routing_aos"]


def poly_coeffs(polys: list[tuple[float, ...]], dtype=None, device=None) -> Tensor:
    """Stack polynomials (lowest order first) into a zero-padded ``(N, K)`` tensor."""
    K = max(len(p) for p in polys)
    out = torch.zeros(len(polys), K, dtype=dtype, device=device)
    for i, p in enumerate(polys):
        out[i, : len(p)] = torch.tensor(p, dtype=dtype, device=device)
    return out


def eval_poly(c: Tensor, s: Tensor, deriv: int = 0) -> Tensor:
    """Evaluate ``N`` polynomials (or their ``deriv``-th derivatives) at ``s``.

    ``c``: ``(N, K)``; ``s``: ``(..., P)``. Returns ``(..., P, N)``.
    """
    for _ in range(deriv):
        k = torch.arange(1, c.shape[-1], dtype=c.dtype, device=c.device)
        c = c[:, 1:] * k if c.shape[-1] > 1 else torch.zeros_like(c)
        if c.shape[-1] == 0:
            c = torch.zeros(c.shape[0], 1, dtype=c.dtype, device=c.device)
    K = c.shape[-1]
    # Horner's scheme: few ops, exact for constants.
    out = c[:, K - 1].expand(*s.shape, c.shape[0])
    sN = s[..., None]
    for k in range(K - 2, -1, -1):
        out = out * sN + c[:, k]
    return out.clone() if K == 1 else out


def routing(theta_c: Tensor, dist_c: Tensor, s: Tensor, second: bool = False) -> tuple[Tensor, ...]:
    """Tendon positions and derivatives in the body frame.

    Args:
        theta_c, dist_c: ``(N, K)`` polynomial coefficients of ``θ(σ)`` and ``D(σ)``.
        s: material arc length ``σ``, ``(..., P)`` (m).
        second: also return ``r̈``.

    Returns:
        ``r, ṙ`` (and ``r̈``), each ``(..., P, N, 3)``; derivatives are with respect to ``σ``.
    """
    th = eval_poly(theta_c, s)
    th1 = eval_poly(theta_c, s, 1)
    D = eval_poly(dist_c, s)
    D1 = eval_poly(dist_c, s, 1)
    sn, cs = torch.sin(th), torch.cos(th)
    z = torch.zeros_like(th)
    e = torch.stack((sn, cs, z), -1)  # direction
    ep = torch.stack((cs, -sn, z), -1)  # d e / d θ
    r = D[..., None] * e
    rd = D1[..., None] * e + (D * th1)[..., None] * ep
    if not second:
        return r, rd
    th2 = eval_poly(theta_c, s, 2)
    D2 = eval_poly(dist_c, s, 2)
    # e'' = -e θ'^2 + ep θ''
    rdd = D2[..., None] * e + (2 * D1 * th1 + D * th2)[..., None] * ep - (D * th1 * th1)[..., None] * e
    return r, rd, rdd


def routing_soa(r: Tensor, rd: Tensor) -> list[Tensor]:
    """The kernels' layout of the routing: ``r, ṙ (B|1, P, N, 3)`` -> contiguous
    ``[r_x, r_y, ṙ_x, ṙ_y]``, each ``(N, B|1, P)`` (the routing lies in the cross-section plane,
    so the z components are dropped)."""
    return [c.permute(2, 0, 1).contiguous() for c in (r[..., 0], r[..., 1], rd[..., 0], rd[..., 1])]


def routing_aos(parts: list[Tensor]) -> tuple[Tensor, Tensor]:
    """The inverse of :func:`routing_soa`: ``[r_x, r_y, ṙ_x, ṙ_y]`` ``(N, B|1, P)`` ->
    ``r, ṙ (B|1, P, N, 3)`` with zero z components."""
    rx, ry, rdx, rdy = parts
    z = torch.zeros_like(rx)
    return (torch.stack((rx, ry, z), -1).permute(1, 2, 0, 3), torch.stack((rdx, rdy, z), -1).permute(1, 2, 0, 3))
