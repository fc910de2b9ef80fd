"""Reference path: the full Rucker & Webster (2011) tendon-robot ODE in ``(p, R, v, u)``.

Integrated with :func:`torchdiffeq.odeint` (adaptive ``dopri5`` by default) over the exposed
backbone. Without external load the base strains come from the local equilibrium at the base
(the tip boundary condition then holds by construction). A multi-segment robot is integrated
segment by segment with the tendons that run through each, and at a termination the strains
jump so that the section's wrench plus the pull of the tendons through it is continuous
(:func:`_jump`). With a tip force ``F`` and moment ``M``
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
from .statics import _residual_and_jacobian, solve_strains, strain_residual, tendon_tangents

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


def _segments(robot: TendonRobot, ell: Tensor):
    """:meth:`TendonRobot.exposed_segments` for ``ell (B,)``, with ``loaded`` always a tensor."""
    return [(lo, hi, torch.ones_like(robot._ends)[None] if m is None else m) for lo, hi, m in robot.exposed_segments(ell)]


def _jump(robot: TendonRobot, x: Tensor, tau_in: Tensor, tau_out: Tensor, sigma: Tensor, iters: int = 20) -> Tensor:
    """Strains ``(B, 6)`` just distal of a tendon termination at ``sigma (B,)``: the rod's internal
    wrench plus the pull of the tendons through the section (``strain_residual``) is continuous
    there, so ``F(x⁺; τ_out) = F(x⁻; τ_in)`` (Rucker & Webster 2011: the ending tendons' point
    force and moment at their last disk balance the wrench they stop carrying). Newton,
    recorded (the reference path's derivative)."""
    r, rd = routing(robot.theta_c, robot.dist_c, sigma[:, None])
    target = strain_residual(x[:, None], tau_in, r, rd, robot.kse, robot.kbt)
    y = x[:, None]
    for _ in range(iters):
        F, J, _ = _residual_and_jacobian(y, tau_out, r, rd, robot.kse, robot.kbt)
        dy = torch.linalg.solve(J, (F - target)[..., None])[..., 0]
        y = y - dy
        if float(dy.detach().abs().max()) < 1e-15 * max(1.0, float(y.detach().abs().max())):
            break
    return y[:, 0]


def _integrate(robot, tau, ell, R0, x0, counts, method, rtol, atol, max_steps=None):
    """The state ``(p, R, v, u)`` at ``counts[k]`` equally spaced points of every segment (both
    ends), integrated segment by segment with the loading tendons' tensions and the jump
    conditions at every termination; ``(B, Σ counts − K + 1, 18)`` (a boundary once, the
    proximal limit)."""
    B = tau.shape[0]
    adaptive = method in ("dopri5", "dopri8", "bosh3", "adaptive_heun")
    y = torch.cat((torch.zeros(B, 3, dtype=tau.dtype, device=tau.device), R0.reshape(B, 9), x0), -1)
    segs = _segments(robot, ell)
    out = []
    for k, ((lo, hi, loaded), n) in enumerate(zip(segs, counts)):
        tk = tau * loaded
        length = hi - lo
        if k:  # across the termination at lo: the strains jump
            prev = segs[k - 1][2]
            y = torch.cat((y[:, :12], _jump(robot, y[:, 12:], tau * prev, tk, lo)), -1)

        def f(t, y, tk=tk, lo=lo, length=length):
            R = y[:, 3:12].reshape(B, 3, 3)
            pd, Rd, vd, ud = rucker_rhs(robot, tk, lo + length * t, R, y[:, 12:15], y[:, 15:18])
            return length[:, None] * torch.cat((pd, Rd.reshape(B, 9), vd, ud), -1)

        ts = torch.linspace(0, 1, n, dtype=tau.dtype, device=tau.device)
        opts = ({"max_num_steps": int(max_steps)} if max_steps else {}) if adaptive else {"step_size": 1.0 / (n - 1)}
        ys = odeint(f, y, ts, method=method, rtol=rtol, atol=atol, options=opts).transpose(0, 1)
        out.append(ys if not k else ys[:, 1:])
        y = ys[:, -1]
    return out[0] if len(out) == 1 else torch.cat(out, 1)  # (B, S, 18)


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
    """Tip boundary-condition residual in body-frame force/moment units, ``(B, 6)``; ``tau`` the
    tensions of the tendons that reach the tip (the others zero)."""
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
    segs = _segments(robot, ell)
    x0 = solve_strains(tau * segs[0][2], r0, rd0, robot.kse, robot.kbt).x[:, 0]
    tau_tip = tau * segs[-1][2]
    loaded = tip_force is not None or tip_moment is not None
    zeros = torch.zeros(B, 3, dtype=q.dtype, device=q.device)
    F = zeros if tip_force is None else torch.as_tensor(tip_force, dtype=q.dtype, device=q.device).expand(B, 3)
    M = zeros if tip_moment is None else torch.as_tensor(tip_moment, dtype=q.dtype, device=q.device).expand(B, 3)
    its, lam, message = 0, 1.0, ""
    if loaded:
        x0, lam, its, message = _shoot(robot, tau.detach(), ell.detach(), R0.detach(), x0.detach(), F.detach(),
                                       M.detach(), method, rtol, atol, shooting_tol, shooting_iters, max_steps,
                                       time_limit_s)
    ys = _integrate(robot, tau, ell, R0, x0, robot.node_counts(S), method, rtol, atol)
    res = _tip_residual(robot, tau_tip, ys[:, -1], lam * F, lam * M).abs().amax(-1)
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

    tau_tip = tau * _segments(robot, ell)[-1][2]

    def residual(x, lam, grad=False):
        def run():
            ys = _integrate(robot, tau, ell, R0, x, (2,) * len(robot.spec.segments), method, rtol, atol, max_steps)
            return _tip_residual(robot, tau_tip, ys[:, -1], lam * F, lam * M)
        with torch.set_grad_enabled(grad):
            return _bounded(run)

    def jacobian(x, lam):
        """``∂r/∂x (B, 6, 6)`` of the integration as it runs (autograd; a row depends on its own
        base strains only, so the six reverse passes are one vmapped pass)."""
        xg = x.clone().requires_grad_(True)
        r = residual(xg, lam, True)
        eye = torch.eye(6, dtype=r.dtype, device=r.device)[:, None].expand(6, *r.shape)
        return torch.autograd.grad(r, xg, grad_outputs=eye, is_grads_batched=True)[0].transpose(0, 1)

    def newton(x, lam):
        """Damped Newton at load fraction ``lam``: ``(x, converged)``. Three damped steps in a
        row mean the load step is too large for Newton's basin: it gives up, and the
        continuation takes a smaller one."""
        nonlocal total
        try:
            res = residual(x, lam)
        except _Diverged:
            return x, False
        damped = 0
        for _ in range(iters):
            if float(res.abs().max()) < tol:
                return x, True
            if time.perf_counter() - t0 > time_limit_s:
                return x, False
            total += 1
            try:
                J = jacobian(x, lam)
            except _Diverged:
                return x, False
            try:
                dx = torch.linalg.solve(J, res[..., None])[..., 0]
            except RuntimeError:  # a singular Jacobian
                return x, False
            norm = res.norm(dim=-1)
            step = torch.ones(len(x), 1, dtype=x.dtype)
            for _ in range(8):  # backtracking per row until the residual falls
                try:
                    r_try = residual(x - step * dx, lam)
                    ok = r_try.norm(dim=-1) < norm
                except _Diverged:
                    r_try, ok = None, torch.zeros(len(x), dtype=torch.bool)
                if bool(ok.all()):
                    break
                step = torch.where(ok[:, None], step, 0.5 * step)
            else:
                return x, False
            x, res = x - step * dx, r_try
            damped = damped + 1 if bool((step < 1).any()) else 0
            if damped == 3 and float(res.abs().max()) >= tol:
                return x, False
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
