"""Tip Jacobian by forward sensitivities (no autograd graph, no finite differences).

For the unloaded rod the strains at each arc length are a local function of the tensions and the
material coordinate, so all derivatives of the tip position follow from the FK solution itself:

* tensions: the implicit function theorem gives the strain sensitivity at every node,
  ``∂x/∂τ_n = −J⁻¹ [t_n; r_n × t_n]`` (the backend's :meth:`~tdcr_torch.robot.backends.Backend.strain_tangents`). A strain perturbation ``(δv, δu)`` at ``s`` moves the
  tip by ``R(s) δv + (R(s) δu) × (p_tip − p(s))`` per unit length, so

      ∂p_tip/∂τ_n = ∫_0^ℓ R ∂v/∂τ_n + (R ∂u/∂τ_n) × (p_tip − p) ds     (Simpson on the nodes);

  on a multi-segment robot the integral is a sum over the segments (the strains jump at a
  termination, so no Simpson panel crosses one), ``∂x/∂τ_n = 0`` where tendon ``n`` has ended,
  and a segment's first node takes the strains just distal of the termination;

* insertion ``ℓ``: more material leaves the base with the strains it already has (they depend on
  the material coordinate only), i.e. a segment ``ds`` is prepended at the base:
  ``∂p_tip/∂ℓ = R_0 v(0) + (R_0 u(0)) × p_tip``;
* base rotation ``β``: ``∂p_tip/∂β = e_z × p_tip``.

These are the derivatives of the continuum map, evaluated with the FK's own discretization, so
they differ from the derivative of the discrete FK (what autograd gives) by the discretization
error (about 1e-7 relative for the paper robots at their default grids; `tests/test_ik.py` checks
them against autograd). The IK (:func:`tdcr_torch.robot.ik.solve_ik`, ``jacobian="sensitivity"``)
uses them: convergence is always judged on the FK's own tip, so the small difference changes
only the path, not the accuracy of the solution. Cost: one extra linear solve per node with N
right-hand sides and a quadrature, instead of a backward pass through the whole FK graph.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .robot import FKResult, TendonRobot
from .routing import routing
from .statics import solve_strains

__all__ = ["tip_jacobian_sensitivity"]


def _simpson_weights(S: int, dtype, device) -> Tensor:
    """Composite Simpson weights on ``S`` equally spaced nodes of unit spacing (trapezoid on the
    last interval when ``S − 1`` is odd). ``(S,)``."""
    w = torch.zeros(S, dtype=dtype, device=device)
    m = (S - 1) // 2 * 2  # intervals covered by Simpson
    if m:
        w[0:m + 1:2] += 2.0 / 3.0
        w[1:m:2] += 4.0 / 3.0
        w[0] -= 1.0 / 3.0
        w[m] -= 1.0 / 3.0
    if m < S - 1:
        w[m] += 0.5
        w[m + 1] += 0.5
    return w


def tip_jacobian_sensitivity(robot: TendonRobot, q: Tensor, *, n_nodes: int | None = None,
                             fk: FKResult | None = None) -> tuple[Tensor, Tensor]:
    """Tip position and Jacobian from forward sensitivities.

    Args:
        robot: the robot.
        q: configurations ``(B, n_q)``.
        n_nodes: FK discretization (default: the spec's).
        fk: an already computed ``robot.fk(q, n_nodes=...)`` to reuse.

    Returns:
        ``tip (B, 3)`` and ``J (B, 3, n_q)`` (columns ordered as ``q``), without autograd graphs.

    Where the backend has a one-call forward (``"c"``), FK and Jacobian are one native call
    (:meth:`TendonRobot.fk_and_tip_jacobian`, the same formulas in ``csrc/fk.c``; ``fk`` is then
    not needed: recomputing it there costs less than the torch operations below).
    """
    with torch.no_grad():
        both = robot.fk_and_tip_jacobian(q, n_nodes=n_nodes)
        if both is not None:
            return both[0].tip, both[1]
        res = robot.fk(q, n_nodes=n_nodes) if fk is None else fk
        tau, ell, beta = robot.split_q(q)
        B, S = res.positions.shape[:2]
        x = torch.cat((res.v, res.u), -1)  # (B, S, 6) at the nodes
        # R δv + (R δu) × (p_tip − p) = R (δv + δu × d̃), d̃ = Rᵀ (p_tip − p) the lever arm in the
        # body frame: the cross product on (N, B, S) component planes, one rotation per node
        R = res.rotations  # (B, S, 3, 3)
        d = (R.mT @ (res.tip[:, None] - res.positions)[..., None])[..., 0].permute(2, 0, 1)  # (3, B, S)
        total = 0
        o = 0  # the segment's first node; segments share their boundary node (FK keeps its proximal limit)
        for Sk, (_, _, loaded) in zip(robot.node_counts(S), robot.exposed_segments(ell)):
            sl = slice(o, o + Sk)
            tk = tau if loaded is None else tau * loaded
            xk = x[:, sl]
            if o:  # the distal limit at the termination: the local equilibrium of the tendons that go on
                r, rd = routing(robot.theta_c, robot.dist_c, res.sigma[:, o:o + 1])
                x0 = solve_strains(tk, r, rd, robot.kse, robot.kbt, x0=xk[:, :1]).x
                xk = torch.cat((x0, xk[:, 1:]), 1)
            dx = robot.backend.strain_tangents(xk, tk, robot.theta_c, robot.dist_c, res.sigma[:, sl], ell is None,
                                               robot.kse, robot.kbt)  # (N, 6, B, Sk)
            if loaded is not None:  # a tendon ended before the segment does not move it
                dx = dx * loaded.T[:, None, :, None]
            a, b, dk = dx[:, :3], dx[:, 3:], d[:, :, sl]  # (N, 3, B, Sk)
            c = torch.stack((a[:, 0] + b[:, 1] * dk[2] - b[:, 2] * dk[1],
                             a[:, 1] + b[:, 2] * dk[0] - b[:, 0] * dk[2],
                             a[:, 2] + b[:, 0] * dk[1] - b[:, 1] * dk[0]), 1)  # (N, 3, B, Sk)
            h = res.s[:, o + 1] - res.s[:, o]  # (B,)
            ws = _simpson_weights(Sk, x.dtype, x.device)
            Rw = (R[:, sl] * (ws * h[:, None])[..., None, None]).permute(0, 2, 1, 3).reshape(B, 3, 3 * Sk)
            total = total + Rw @ c.permute(2, 3, 1, 0).reshape(B, 3 * Sk, -1)  # Σ_s Σ_j R_ij w_s h c_j -> (B, 3, N)
            o += Sk - 1
        cols = [total]
        tip = res.tip
        if ell is not None:
            R0 = R[:, 0]
            d_ell = (R0 @ res.v[:, 0, :, None])[..., 0] + torch.linalg.cross((R0 @ res.u[:, 0, :, None])[..., 0], tip)
            cols.append(d_ell[..., None])
        if beta is not None:
            ez = torch.zeros_like(tip)
            ez[:, 2] = 1
            cols.append(torch.linalg.cross(ez, tip)[..., None])
        return tip, torch.cat(cols, -1)
