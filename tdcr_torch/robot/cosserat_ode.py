"""Reference path: the full Rucker & Webster (2011) tendon-robot ODE in ``(p, R, v, u)``.

Integrated with :func:`torchdiffeq.odeint` (adaptive ``dopri5`` by default) over the exposed
backbone. Without external load the base strains come from the local equilibrium at the base
(the tip boundary condition then holds by construction). With a tip force ``F`` and moment ``M``
(base frame, N and N m) the base strains are found by shooting (Newton on the six base strains
with an autograd Jacobian) so that the tip satisfies

    K_se (v − e3) = Rᵀ F − Σ τ_i t_i,        K_bt u = Rᵀ M − Σ τ_i r_i × t_i.

This path is slower than :meth:`TendonRobot.fk` and exists to check it and to take tip loads.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchdiffeq import odeint

from .lie import hat, rot_z
from .robot import TendonRobot
from .routing import routing
from .statics import solve_strains, tendon_tangents

__all__ = ["fk_ode", "rucker_rhs"]


def rucker_rhs(robot: TendonRobot, tau: Tensor, sigma: Tensor, R: Tensor, v: Tensor, u: Tensor):
    """Derivatives ``(p', R', v', u')`` of the Rucker ODE (no distributed load).

    Shapes: ``tau (B, N)``, ``sigma (B,)``, ``R (B, 3, 3)``, ``v, u (B, 3)``.
    """
    r, rd, rdd = routing(robot.theta_c, robot.dist_c, sigma[:, None], second=True)
    r, rd, rdd = r[:, 0], rd[:, 0], rdd[:, 0]  # (B, N, 3)
    uN = u[:, None].expand_as(r)
    pb = torch.linalg.cross(uN, r) + rd + v[:, None]  # ṗ_i in the body frame
    npb = torch.linalg.vector_norm(pb, dim=-1)[..., None, None]
    Hp = hat(pb)
    Ai = -tau[..., None, None] * (Hp @ Hp) / npb**3  # (B, N, 3, 3)
    Hr = hat(r)
    Gi = -Ai @ Hr
    ai = (Ai @ (torch.linalg.cross(uN, pb) + torch.linalg.cross(uN, rd) + rdd)[..., None])[..., 0]
    A = Ai.sum(1)
    G = Gi.sum(1)
    Bm = (Hr @ Ai).sum(1)
    H = (Hr @ Gi).sum(1)
    a = ai.sum(1)
    b = torch.linalg.cross(r, ai).sum(1)
    e3 = torch.zeros_like(v)
    e3[:, 2] = 1
    kse, kbt = robot.kse, robot.kbt
    c = -torch.linalg.cross(u, kbt * u) - torch.linalg.cross(v, kse * (v - e3)) - b
    d = -torch.linalg.cross(u, kse * (v - e3)) - a
    M = torch.cat((torch.cat((torch.diag_embed(kse.expand_as(v)) + A, G), -1),
                   torch.cat((Bm, torch.diag_embed(kbt.expand_as(u)) + H), -1)), -2)
    vu_dot = torch.linalg.solve(M, torch.cat((d, c), -1)[..., None])[..., 0]
    p_dot = (R @ v[..., None])[..., 0]
    R_dot = R @ hat(u)
    return p_dot, R_dot, vu_dot[:, :3], vu_dot[:, 3:]


def _integrate(robot, tau, ell, R0, x0, S, method, rtol, atol):
    B = tau.shape[0]
    L = robot.length

    def f(t, y):
        R = y[:, 3:12].reshape(B, 3, 3)
        sigma = (L - ell) + ell * t
        pd, Rd, vd, ud = rucker_rhs(robot, tau, sigma, R, y[:, 12:15], y[:, 15:18])
        return ell[:, None] * torch.cat((pd, Rd.reshape(B, 9), vd, ud), -1)

    y0 = torch.cat((torch.zeros(B, 3, dtype=tau.dtype, device=tau.device), R0.reshape(B, 9), x0), -1)
    ts = torch.linspace(0, 1, S, dtype=tau.dtype, device=tau.device)
    opts = {} if method in ("dopri5", "dopri8", "bosh3", "adaptive_heun") else {"step_size": 1.0 / (S - 1)}
    ys = odeint(f, y0, ts, method=method, rtol=rtol, atol=atol, options=opts)
    return ys.transpose(0, 1)  # (B, S, 18)


def _tip_residual(robot, tau, yL, F, M):
    """Tip boundary-condition residual in body-frame force/moment units, ``(B, 6)``."""
    R = yL[:, 3:12].reshape(-1, 3, 3)
    v, u = yL[:, 12:15], yL[:, 15:18]
    sigma = torch.full_like(tau[:, 0], robot.length)
    r, rd = routing(robot.theta_c, robot.dist_c, sigma[:, None])
    x = torch.cat((v, u), -1)[:, None]
    _, t = tendon_tangents(x, r, rd)
    f = tau[:, None, :, None] * t
    e3 = torch.zeros_like(v)
    e3[:, 2] = 1
    n_res = robot.kse * (v - e3) + f.sum((1, 2)) - (R.mT @ F[..., None])[..., 0]
    m_res = robot.kbt * u + torch.linalg.cross(r, f).sum((1, 2)) - (R.mT @ M[..., None])[..., 0]
    return torch.cat((n_res, m_res), -1)


def fk_ode(
    robot: TendonRobot,
    q: Tensor,
    *,
    tip_force: Tensor | None = None,
    tip_moment: Tensor | None = None,
    n_nodes: int | None = None,
    method: str = "dopri5",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    shooting_tol: float = 1e-10,
    shooting_iters: int = 20,
) -> dict[str, Tensor]:
    """Forward kinematics by integrating the full Rucker ODE.

    Args:
        robot: the robot.
        q: ``(B, n_q)`` configurations.
        tip_force, tip_moment: optional external tip loads in the base frame, ``(B, 3)`` or ``(3,)``
            (N, N m).
        n_nodes: output nodes ``S`` (default: the spec's).
        method, rtol, atol: torchdiffeq solver settings.
        shooting_tol: tolerance on the tip residual (N, N m) when shooting.

    Returns:
        dict with ``tip (B, 3)``, ``positions (B, S, 3)``, ``rotations (B, S, 3, 3)``,
        ``v, u (B, S, 3)``, ``tip_residual (B,)`` (N / N m) and ``shooting_iterations``.
    """
    q = robot.check_q(q)
    if q.ndim != 2:
        raise ValueError(f"q: fk_ode expects shape (B, {robot.n_q}), got {tuple(q.shape)}")
    B = q.shape[0]
    S = int(n_nodes or robot.spec.backbone.n_nodes)
    tau, ell, beta = robot.split_q(q)
    if ell is None:
        ell = torch.full_like(tau[:, 0], robot.length)
    R0 = rot_z(beta) if beta is not None else torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3)
    sigma0 = (robot.length - ell)[:, None]
    r0, rd0 = routing(robot.theta_c, robot.dist_c, sigma0)
    x0 = solve_strains(tau, r0, rd0, robot.kse, robot.kbt).x[:, 0]
    loaded = tip_force is not None or tip_moment is not None
    zeros = torch.zeros(B, 3, dtype=q.dtype, device=q.device)
    F = zeros if tip_force is None else torch.as_tensor(tip_force, dtype=q.dtype, device=q.device).expand(B, 3)
    M = zeros if tip_moment is None else torch.as_tensor(tip_moment, dtype=q.dtype, device=q.device).expand(B, 3)
    its = 0
    if loaded:
        x = x0.detach().clone()
        for its in range(1, shooting_iters + 1):
            xg = x.clone().requires_grad_(True)
            with torch.enable_grad():
                ys = _integrate(robot, tau.detach(), ell.detach(), R0.detach(), xg, 2, method, rtol, atol)
                res = _tip_residual(robot, tau.detach(), ys[:, -1], F.detach(), M.detach())
                # Per-element 6x6 Jacobians (batch elements are independent).
                Jrows = [torch.autograd.grad(res[:, k].sum(), xg, retain_graph=k < 5)[0] for k in range(6)]
            J = torch.stack(Jrows, 1)
            dx = torch.linalg.solve(J, res.detach()[..., None])[..., 0]
            x = x - dx
            if float(res.detach().abs().max()) < shooting_tol:
                break
        x0 = x
    ys = _integrate(robot, tau, ell, R0, x0, S, method, rtol, atol)
    res = _tip_residual(robot, tau, ys[:, -1], F, M).abs().amax(-1)
    return {
        "tip": ys[:, -1, :3],
        "positions": ys[..., :3],
        "rotations": ys[..., 3:12].reshape(B, S, 3, 3),
        "v": ys[..., 12:15],
        "u": ys[..., 15:18],
        "tip_residual": res,
        "shooting_iterations": its,
    }
