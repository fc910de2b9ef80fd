"""Reference path: the full Rucker & Webster (2011) tendon-robot ODE in ``(p, R, v, u)``.

Integrated with :func:`torchdiffeq.odeint` (adaptive ``dopri5`` by default) over the exposed
backbone. Without external load the base strains come from the local equilibrium at the base
(the tip boundary condition then holds by construction). With a tip force ``F`` and moment ``M``
(base frame, N and N m) the base strains are found by shooting (Newton on the six base strains
with an autograd Jacobian) so that the tip satisfies

    K_se (v − e3) = Rᵀ F − Σ τ_i t_i,        K_bt u = Rᵀ M − Σ τ_i r_i × t_i.

The shooting is bounded: each Newton step is backtracked until the residual falls, each
integration may take at most ``max_steps`` solver steps (a step that drives the rod into a
stiff blow-up is rejected rather than integrated for ever), and where the full load cannot be
reached from the unloaded state the load is applied by continuation (fractions of it, the step
grown on success and halved on failure). It gives up after ``time_limit_s`` with
``converged`` false and a ``message``, never hangs.

This path is slower than :meth:`TendonRobot.fk` and exists to check it and to take tip loads.
"""

from __future__ import annotations

import time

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


def _integrate(robot, tau, ell, R0, x0, S, method, rtol, atol, max_steps=None):
    B = tau.shape[0]
    L = robot.length

    def f(t, y):
        R = y[:, 3:12].reshape(B, 3, 3)
        sigma = (L - ell) + ell * t
        pd, Rd, vd, ud = rucker_rhs(robot, tau, sigma, R, y[:, 12:15], y[:, 15:18])
        return ell[:, None] * torch.cat((pd, Rd.reshape(B, 9), vd, ud), -1)

    y0 = torch.cat((torch.zeros(B, 3, dtype=tau.dtype, device=tau.device), R0.reshape(B, 9), x0), -1)
    ts = torch.linspace(0, 1, S, dtype=tau.dtype, device=tau.device)
    adaptive = method in ("dopri5", "dopri8", "bosh3", "adaptive_heun")
    opts = ({"max_num_steps": int(max_steps)} if max_steps else {}) if adaptive else {"step_size": 1.0 / (S - 1)}
    ys = odeint(f, y0, ts, method=method, rtol=rtol, atol=atol, options=opts)
    return ys.transpose(0, 1)  # (B, S, 18)


class _Diverged(Exception):
    """An integration that left the solver's step budget or produced non-finite values."""


def _bounded(fn):
    """``fn()``, with torchdiffeq's exhausted step budget (an ``AssertionError``) and non-finite
    output as :class:`_Diverged`."""
    try:
        out = fn()
    except AssertionError as e:  # torchdiffeq: 'max_num_steps exceeded'
        raise _Diverged(str(e)) from None
    if not all(bool(torch.isfinite(o).all()) for o in (out if isinstance(out, tuple) else (out,))):
        raise _Diverged("non-finite state")
    return out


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
    max_steps: int = 20000,
    time_limit_s: float = 120.0,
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
        shooting_iters: Newton iterations per load step.
        max_steps: solver steps one adaptive integration may take (a trial state that needs more
            is rejected).
        time_limit_s: wall-clock bound of the shooting; past it the result is returned with
            ``converged`` false.

    Returns:
        dict with ``tip (B, 3)``, ``positions (B, S, 3)``, ``rotations (B, S, 3, 3)``,
        ``v, u (B, S, 3)``, ``tip_residual (B,)`` (N / N m), ``shooting_iterations`` (Newton
        iterations in all), ``converged (B,)`` (the tip residual below ``shooting_tol``; always
        true without load), ``load_fraction`` (the share of the load the returned state carries:
        1 unless the continuation stopped short) and ``message`` (``""``, or why it stopped).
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
    its, lam, message = 0, 1.0, ""
    if loaded:
        x0, lam, its, message = _shoot(robot, tau.detach(), ell.detach(), R0.detach(), x0.detach(), F.detach(),
                                       M.detach(), method, rtol, atol, shooting_tol, shooting_iters, max_steps,
                                       time_limit_s)
    ys = _integrate(robot, tau, ell, R0, x0, S, method, rtol, atol)
    res = _tip_residual(robot, tau, ys[:, -1], lam * F, lam * M).abs().amax(-1)
    if not loaded:
        converged = torch.ones_like(res, dtype=torch.bool)
    else:  # the state carries the whole load and satisfies the tip condition
        converged = (res < max(shooting_tol, 1e-9)) & (lam == 1.0)
    return {
        "tip": ys[:, -1, :3],
        "positions": ys[..., :3],
        "rotations": ys[..., 3:12].reshape(B, S, 3, 3),
        "v": ys[..., 12:15],
        "u": ys[..., 15:18],
        "tip_residual": res,
        "shooting_iterations": its,
        "converged": converged,
        "load_fraction": lam,
        "message": message,
    }


def _shoot(robot, tau, ell, R0, x, F, M, method, rtol, atol, tol, iters, max_steps, time_limit_s):
    """Base strains ``x (B, 6)`` for the tip load ``F, M``: damped Newton, by load continuation
    where the full load fails from the unloaded state. Returns ``(x, load_fraction, iterations,
    message)``; the state carries ``load_fraction`` of the load (1 when it converged)."""
    t0 = time.perf_counter()
    total = 0

    def residual(x, lam, grad):
        def run():
            ys = _integrate(robot, tau, ell, R0, x, 2, method, rtol, atol, max_steps)
            return _tip_residual(robot, tau, ys[:, -1], lam * F, lam * M)
        if not grad:
            with torch.no_grad():
                return _bounded(run)
        return _bounded(run)

    def newton(x, lam):
        """Damped Newton at load fraction ``lam``: ``(x, converged)``."""
        nonlocal total
        try:
            res = residual(x, lam, False)
        except _Diverged:
            return x, False
        for _ in range(iters):
            if float(res.abs().max()) < tol:
                return x, True
            if time.perf_counter() - t0 > time_limit_s:
                return x, False
            total += 1
            xg = x.clone().requires_grad_(True)
            with torch.enable_grad():
                try:
                    r = residual(xg, lam, True)
                except _Diverged:
                    return x, False
                J = torch.stack([torch.autograd.grad(r[:, k].sum(), xg, retain_graph=k < 5)[0] for k in range(6)], 1)
            try:
                dx = torch.linalg.solve(J, res[..., None])[..., 0]
            except RuntimeError:  # a singular Jacobian
                return x, False
            norm = res.norm(dim=-1)
            step = torch.ones(len(x), 1, dtype=x.dtype)
            for _ in range(8):  # backtracking per row until the residual falls
                try:
                    r_try = residual(x - step * dx, lam, False)
                    ok = r_try.norm(dim=-1) < norm
                except _Diverged:
                    r_try, ok = None, torch.zeros(len(x), dtype=torch.bool)
                if bool(ok.all()):
                    break
                step = torch.where(ok[:, None], step, 0.5 * step)
            else:
                return x, False
            x, res = x - step * dx, r_try
        return x, bool(float(res.abs().max()) < tol)

    xs, ok = newton(x, 1.0)
    if ok:
        return xs, 1.0, total, ""
    lam, dl = 0.0, 0.25  # continuation from the unloaded state
    while lam < 1.0:
        if time.perf_counter() - t0 > time_limit_s:
            return x, lam, total, f"shooting stopped at the time limit ({time_limit_s:g} s) with {lam:.3g} of the load"
        target = min(1.0, lam + dl)
        xt, ok = newton(x, target)
        if ok:
            x, lam, dl = xt, target, min(0.5, 1.5 * dl)
        else:
            dl *= 0.5
            if dl < 1.0 / 1024:
                return x, lam, total, (f"shooting did not converge beyond {lam:.3g} of the load (load steps below "
                                       "1/1024)")
    return x, 1.0, total, ""
