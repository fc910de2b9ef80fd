"""Inverse kinematics on the tip position: bounded, batched damped least squares.

* :func:`solve_ik` — Levenberg–Marquardt with Marquardt column scaling and adaptive damping, box
  bounds handled by projection plus an active set (a variable sitting on a bound whose descent
  direction points outwards is frozen for that step). ``β`` is wrapped to ``[−π, π)``. Targets are
  solved in parallel; each has its own damping and stops on its own. An unreachable target ends
  at the closest configuration found, with ``converged = False``; never NaN. In float64 on the
  ``"c"`` backend with forward sensitivities a solve is one native call (``csrc/lm.c``: one target's
  loop, or a batch's lockstep loop whose trials are one forward call per iteration), each step
  on host floats (:func:`_lm_step_host`); the tensor loop is the float32 and other backends' path.
* :func:`solve_ik_trajectory` — waypoints solved one after another, each warm-started from the
  previous solution (as the paper executes a plan); a leading batch of trajectories runs in
  parallel.
* :func:`ik_unrolled` — a differentiable solve. ``backward_mode`` chooses how gradients reach the
  targets and ``q0`` (after theseus' ``BackwardMode``):

  - ``"unroll"``: ``K`` fixed damped Gauss–Newton steps recorded by autograd, the Jacobian's own
    dependence on ``q`` included (second derivatives of FK through the unrolled strain solve).
    Exact derivative of the ``K``-step map; gradients reach both the targets and ``q0``.
  - ``"truncated"``: solve without a graph, then unroll only the last ``K`` steps.
  - ``"implicit"``: solve without a graph; gradients from the implicit function theorem at the
    solution (:func:`implicit_sensitivity`: the forward-sensitivity Jacobian, the minimum-norm
    change in the metric of each variable's range, a 3×3 solve in tip space, float32-safe;
    variables on a bound get none); no gradient to ``q0``.

Jacobians (never finite differences): by default forward sensitivities of the FK solution
(:mod:`tdcr_torch.robot.sensitivity`: the implicit-function-theorem strain sensitivities
integrated along the backbone, no autograd graph; within ~1e-6 (plane) to ~2e-5 (pleural)
relative of the discrete FK's derivative); ``jacobian="autograd"`` uses one reverse-mode
backward through the FK, vmapped over the three output coordinates. The differentiable
:func:`ik_unrolled` always uses autograd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ..utils.threads import threads_for
from .modes import BackwardMode, JacobianMode
from .robot import FKResult, TendonRobot
from .sensitivity import tip_jacobian_sensitivity

__all__ = ["implicit_sensitivity", "implicit_ik", "IKResult", "tip_jacobian", "project_q", "seed_table", "restart_configs",
           "solve_ik", "solve_ik_trajectory", "ik_unrolled"]


@dataclass
class IKResult:
    """``q (..., n_q)``, achieved ``tip (..., 3)`` (m), ``error (...)`` = ‖tip − target‖ (m),
    ``iterations (...)`` (LM iterations per target), ``converged (...)`` (error ≤ tol)."""

    q: Tensor
    tip: Tensor
    error: Tensor
    iterations: Tensor
    converged: Tensor

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def project_q(robot: TendonRobot, q: Tensor) -> Tensor:
    """Clamp tensions and insertion into their boxes and wrap ``β`` into ``[−π, π)``."""
    out = torch.minimum(torch.maximum(q, robot.q_lower), robot.q_upper)
    if robot.spec.rotation:  # beta: the raw value wrapped (its "bounds" are the wrap)
        out = robot.wrap_q(torch.cat((out[..., :-1], q[..., -1:]), -1))
    return out


def _jac_from_graph(tip: Tensor, qg: Tensor, create_graph: bool = False) -> Tensor:
    """``J (B, 3, n)`` from a recorded ``tip (B, 3)`` of ``qg (B, n)``: one backward, vmapped over
    the three output coordinates."""
    eye = torch.eye(3, dtype=tip.dtype, device=tip.device)[:, None, :].expand(3, *tip.shape)
    (g,) = torch.autograd.grad(tip, qg, grad_outputs=eye, is_grads_batched=True, create_graph=create_graph)
    return g.movedim(0, 1)


def tip_jacobian(
    robot: TendonRobot, q: Tensor, *, create_graph: bool = False, n_nodes: int | None = None,
    grad_mode: str = "implicit",
) -> tuple[Tensor, Tensor]:
    """Tip position and its Jacobian. ``q (B, n_q)`` -> ``tip (B, 3)``, ``J (B, 3, n_q)``."""
    with torch.enable_grad():
        qg = q if (create_graph and q.requires_grad) else q.detach().requires_grad_(True)
        tip = robot.fk(qg, n_nodes=n_nodes, grad_mode=grad_mode).tip
        J = _jac_from_graph(tip, qg, create_graph=create_graph)  # (B, 3, n_q)
    return (tip if create_graph else tip.detach()), J


def _check_target(robot: TendonRobot, target, name="target") -> Tensor:
    t = torch.as_tensor(target, dtype=robot.dtype, device=robot.device)
    if t.ndim == 0 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3) in metres, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf")
    return t


def _lm_step(robot, q, J, err_vec, lam):
    """One bounded LM step. Shapes: q (B, n), J (B, 3, n), err_vec (B, 3), lam (B,) (or a float
    for all)."""
    g = (J.mT @ err_vec[..., None])[..., 0]  # descent direction for q
    lo, hi = robot.q_lower, robot.q_upper
    frozen = ((q <= lo) & (g < 0)) | ((q >= hi) & (g > 0))
    if robot.spec.rotation:
        frozen[..., -1] = False
    Jf = J * (~frozen)[:, None, :]
    JtJ = Jf.mT @ Jf
    diag = torch.diagonal(JtJ, dim1=-2, dim2=-1)
    scale = diag.clamp_min(1e-12 * diag.amax(-1, keepdim=True).clamp_min(1e-30))
    A = JtJ + torch.diag_embed((lam[:, None] if isinstance(lam, Tensor) else lam) * scale)
    rhs = (Jf.mT @ err_vec[..., None])[..., 0]
    dq = torch.linalg.solve(A, rhs[..., None])[..., 0]
    return project_q(robot, q + dq)


def _put_fk(fk, rows: Tensor, res, sel: Tensor, B: int):
    """``fk`` (an :class:`~tdcr_torch.robot.FKResult` of ``B`` rows, ``None``: not yet allocated)
    with its ``rows`` set to the rows ``sel`` of ``res``; returns it."""
    if fk is None:
        fk = FKResult(**{f.name: (getattr(res, f.name) if f.name == "iterations" else
                                  torch.empty((B,) + getattr(res, f.name).shape[1:], dtype=getattr(res, f.name).dtype,
                                              device=getattr(res, f.name).device)) for f in fields(res)})
    for f in fields(res):
        if f.name == "iterations":
            fk.iterations = max(int(fk.iterations), int(res.iterations))
        else:
            getattr(fk, f.name)[rows] = getattr(res, f.name)[sel]
    return fk


def _lm(robot, x, q, tol, max_iter, lam0, n_nodes, jacobian="sensitivity", start=None, final_jacobian=False,
        want_fk=False):
    """Batched LM loop on flat tensors ``x (B, 3)``, ``q (B, n_q)``.

    Each trial point is evaluated by one FK; its Jacobian is formed only if some trial was
    accepted and its target is still active, so rejected steps and the final, converged step
    cost no Jacobian (on a backend with a one-call forward the trial's FK and Jacobian are one
    native call, cheaper than a second call for the accepted ones). ``jacobian="sensitivity"``: forward sensitivities from the trial's FK
    solution (:mod:`tdcr_torch.robot.sensitivity`, no graph); ``"autograd"``: the trial FK
    records a graph and one vmapped backward gives the Jacobian. ``start``: the tip and Jacobian
    at ``q``, if known. ``final_jacobian``: form the Jacobian at every accepted point (from the
    trial's FK), so that ``J`` is the one at every returned ``q``.

    Returns ``q, tip, err, iters``, the Jacobians ``J (B, 3, n_q)``, ``fresh (B,)``: whether
    ``J`` is the one at the returned ``q``, and the :class:`~tdcr_torch.robot.FKResult` at the
    returned ``q`` where the loop evaluated it (:func:`_lm_one`; with ``want_fk`` on a backend
    with a one-call forward, the trials' results kept for the rows they moved, and one FK for
    the rows no trial moved from a given ``start``), else ``None``.

    With forward sensitivities in float64 on a backend that has it (``"c"``) the loop is one
    native call (:meth:`~tdcr_torch.robot.backends.Backend.lm_batch`, ``csrc/lm.c``): this
    lockstep loop with each row's step :func:`_lm_step_host` (not the tensor step, so it agrees
    with the loop below to rounding, not to the bit), each iteration's trials one forward call,
    and every accepted trial's Jacobian kept (``fresh`` all true). The loop below is the float32
    path, the other backends' and the fallback where a step is exactly singular.
    """
    sens = JacobianMode.resolve(jacobian, "jacobian") is JacobianMode.SENSITIVITY
    B = x.shape[0]
    if B == 1 and sens and robot.backend.fused:
        return _lm_one(robot, x, q, tol, max_iter, lam0, n_nodes, start)
    keep = want_fk and sens and robot.backend.fused  # the FK at the returned q, from the trials
    if sens:  # the loop below in one native call (float64, a backend that has it)
        out = robot._lm_batch_native(x, q, start, tol, max_iter, lam0, n_nodes, keep)
        if out is not None:
            return out
    fk, known = None, torch.zeros(B, dtype=torch.bool, device=robot.device)
    lam = torch.full((B,), lam0, dtype=robot.dtype, device=robot.device)
    iters = torch.zeros(B, dtype=torch.long, device=robot.device)
    if start is not None:  # tip and Jacobian at q known (a warm start from an earlier solve)
        tip, J = start[0].clone(), start[1].clone()
    elif keep:
        res0, J = robot.fk_and_tip_jacobian(q, n_nodes=n_nodes)
        tip = res0.tip.clone()
        fk, known = _put_fk(None, torch.arange(B, device=q.device), res0, torch.arange(B, device=q.device), B), ~known
    elif sens:
        tip, J = tip_jacobian_sensitivity(robot, q, n_nodes=n_nodes)
    else:
        tip, J = tip_jacobian(robot, q, n_nodes=n_nodes)
    err = torch.linalg.vector_norm(x - tip, dim=-1)
    active = err > tol
    fresh = torch.ones(B, dtype=torch.bool, device=q.device)
    for _ in range(max_iter):
        if not bool(active.any()):
            break
        idx = active.nonzero()[:, 0]
        qa, xa = q[idx], x[idx]
        q_try = _lm_step(robot, qa, J[idx], xa - tip[idx], lam[idx])
        J_try = None
        if sens and robot.backend.fused:  # the trial's FK and Jacobian in one native call
            res, J_try = robot.fk_and_tip_jacobian(q_try, n_nodes=n_nodes)
            tip_try = res.tip
        elif sens:
            with torch.no_grad():
                res = robot.fk(q_try, n_nodes=n_nodes)
            tip_try = res.tip
        else:
            with torch.enable_grad():
                qg = q_try.detach().requires_grad_(True)
                tip_g = robot.fk(qg, n_nodes=n_nodes).tip
            tip_try = tip_g.detach()
        err_try = torch.linalg.vector_norm(xa - tip_try, dim=-1)
        better = err_try < err[idx]
        iters[idx] += 1
        acc = idx[better]
        q[acc], tip[acc], err[acc] = q_try[better], tip_try[better], err_try[better]
        if keep and acc.numel():
            fk = _put_fk(fk, acc, res, better, B)
            known[acc] = True
        lam[idx] = torch.where(better, (lam[idx] / 3).clamp_min(1e-9), lam[idx] * 4)
        # Done: reached, or damping so large that no step helps any more (stalled at the boundary).
        active = (err > tol) & (lam < 1e8)
        need = better if final_jacobian else better & active[idx]
        fresh[acc] = False
        fresh[idx[need]] = True
        if bool(need.any()):
            if J_try is not None:
                J[idx[need]] = J_try[need]
            elif sens:
                J[idx[need]] = tip_jacobian_sensitivity(robot, q_try[need], n_nodes=n_nodes, fk=res.index(need))[1]
            else:
                J[idx[need]] = _jac_from_graph(tip_g, qg)[need]
    if keep and not bool(known.all()):  # rows no trial moved from a given start
        rest = (~known).nonzero()[:, 0]
        with torch.no_grad():
            fk = _put_fk(fk, rest, robot.fk(q[rest], n_nodes=n_nodes, check_bounds=False), torch.arange(len(rest)), B)
    return q, tip, err, iters, J, fresh, fk if keep else None


def _lm_step_host(robot, q: list, J: list, e: list, lam: float) -> list:
    """:func:`_lm_step` for one configuration on host floats (float64): ``q (n)``, ``J (3, n)``,
    ``e (3)`` lists; the same frozen set, column scaling, solve (LU with partial pivoting) and
    projection; ``None`` for an exactly singular system (the caller takes the tensor step, which
    reports it). Some thirty tensor operations on 3 × n numbers cost more than the FK they
    steer."""
    n = len(q)
    lo, hi = robot._q_box_host
    rot = robot.spec.rotation
    g = [J[0][i] * e[0] + J[1][i] * e[1] + J[2][i] * e[2] for i in range(n)]
    live = [not ((q[i] <= lo[i] and g[i] < 0) or (q[i] >= hi[i] and g[i] > 0)) or (rot and i == n - 1)
            for i in range(n)]
    Jf = [[J[r][i] if live[i] else 0.0 for i in range(n)] for r in range(3)]
    A = [[Jf[0][i] * Jf[0][j] + Jf[1][i] * Jf[1][j] + Jf[2][i] * Jf[2][j] for j in range(n)] for i in range(n)]
    floor = 1e-12 * max(max(A[i][i] for i in range(n)), 1e-30)
    for i in range(n):
        A[i][i] += lam * max(A[i][i], floor)
    b = [Jf[0][i] * e[0] + Jf[1][i] * e[1] + Jf[2][i] * e[2] for i in range(n)]
    for j in range(n):  # Gaussian elimination with partial pivoting (LAPACK's gesv, as torch.linalg.solve)
        p = max(range(j, n), key=lambda r: abs(A[r][j]))
        if A[p][j] == 0:
            return None
        if p != j:
            A[j], A[p], b[j], b[p] = A[p], A[j], b[p], b[j]
        for r in range(j + 1, n):
            f = A[r][j] / A[j][j]
            if f:
                Ar, Aj = A[r], A[j]
                for c in range(j, n):
                    Ar[c] -= f * Aj[c]
                b[r] -= f * b[j]
    dq = [0.0] * n
    for i in reversed(range(n)):
        dq[i] = (b[i] - sum(A[i][k] * dq[k] for k in range(i + 1, n))) / A[i][i]
    out = [min(max(q[i] + dq[i], lo[i]), hi[i]) for i in range(n)]
    if rot:  # β: the raw value wrapped (lie.wrap_angle; Python's % is torch.remainder's floored modulo)
        out[-1] = (q[-1] + dq[-1] + math.pi) % (2 * math.pi) - math.pi
    return out


def _lm_one(robot, x, q, tol, max_iter, lam0, n_nodes, start):
    """:func:`_lm` for one target (``x (1, 3)``, ``q (1, n_q)``) on a backend with a one-call
    forward: the same iteration, the same damping schedule and stopping rule, with its control
    flow on host scalars (no index tensors), and every trial's FK and Jacobian from one native
    call (:meth:`TendonRobot.fk_and_tip_jacobian`), so that an accepted step needs no second
    call. The Jacobian returned is always the one at the returned ``q``, and so is the FK result
    returned (``None`` only where ``start`` was given and no step was taken). A single warm-started
    solve (the demonstrator's and teleop's tick, the planner's motion) is mostly this loop's
    overhead: in float64 on a backend that has it (``"c"``) the loop is one native call
    (:meth:`~tdcr_torch.robot.backends.Backend.lm_one`, ``csrc/lm.c``: these operations in this
    order, the same result to the last bit); the Python loop below is its reference, the
    float32 path and the fallback. Tests check it against :func:`_lm` on the batched path."""
    out = robot._lm_one_native(x, q, start, tol, max_iter, lam0, n_nodes)  # the loop below in one call (float64)
    if out is not None:
        return out
    fk = None  # the FK at q
    if start is not None:
        tip, J = start[0].clone(), start[1].clone()
    else:
        fk, J = robot.fk_and_tip_jacobian(q, n_nodes=n_nodes)
        tip = fk.tip
    host = robot.dtype == torch.float64  # the step on host floats (float32: the tensor step, in its rounding)
    xl = x[0].tolist()

    def error(t):
        tl = t.reshape(3).tolist()
        e = [xl[0] - tl[0], xl[1] - tl[1], xl[2] - tl[2]]
        return math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), e

    err, e = error(tip)
    lam, iters = float(lam0), 0
    if not host:  # the batched loop keeps lam in the robot's dtype
        lam = float(torch.tensor(lam, dtype=robot.dtype))
    for _ in range(max_iter):
        if not (err > tol and lam < 1e8):
            break
        step = _lm_step_host(robot, q[0].tolist(), J[0].tolist(), e, lam) if host else None
        q_try = _lm_step(robot, q, J, x - tip, lam) if step is None else torch.tensor([step], dtype=robot.dtype)
        res, J_try = robot.fk_and_tip_jacobian(q_try, n_nodes=n_nodes)
        err_try, e_try = error(res.tip)
        iters += 1
        if err_try < err:
            q, tip, err, e, J, fk = q_try, res.tip, err_try, e_try, J_try, res
            lam = max(lam / 3, 1e-9)
        else:
            lam = lam * 4
        if not host:
            lam = float(torch.tensor(lam, dtype=robot.dtype))
    kw = dict(dtype=robot.dtype, device=robot.device)
    return (q, tip, torch.tensor([err], **kw), torch.tensor([iters], dtype=torch.long, device=robot.device), J,
            torch.ones(1, dtype=torch.bool, device=robot.device), fk)


def seed_table(robot: TendonRobot, n: int = 2048, seed: int = 0) -> tuple[Tensor, Tensor]:
    """A cold-start table: ``n`` configurations spread over the bounds (seeded, deterministic)
    and their tips, ``q (n, n_q)``, ``tip (n, 3)``. Built once per robot and cached on it.

    Tensions are drawn sparse (each tendon slack with probability 1/2), as most of the
    workspace is reached with a few tendons pulled."""
    key = (n, seed, robot.dtype, str(robot.device))
    cache = getattr(robot, "_ik_seed_table", None)
    if cache is not None and cache[0] == key:
        return cache[1], cache[2]
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_q, generator=g, dtype=torch.float64)
    slack = torch.rand(n, robot.n_tendons, generator=g) < 0.5
    u[:, : robot.n_tendons] = torch.where(slack, torch.zeros_like(u[:, : robot.n_tendons]), u[:, : robot.n_tendons])
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * u.to(robot.dtype).to(robot.device)
    with torch.no_grad():
        tip = robot.fk(q).tip
    robot._ik_seed_table = (key, q, tip)
    return q, tip


_M32 = 0xFFFFFFFF


def _mix32(h: Tensor) -> Tensor:
    """An integer finalizer on int64 tensors holding 32-bit values (products stay below 2^63)."""
    h = h ^ (h >> 16)
    h = (h * 0x45D9F3B) & _M32
    h = h ^ (h >> 16)
    h = (h * 0x45D9F3B) & _M32
    return h ^ (h >> 16)


#: the grid (m) targets are rounded to before their restarts are hashed: targets that differ by
#: rounding (the same scene in another frame, mapped back) draw the same restarts
RESTART_GRID = 1e-6


def restart_configs(robot: TendonRobot, target: Tensor, seed: int, k: int) -> Tensor:
    """Restart configurations ``(B, k, n_q)`` for targets ``(B, 3)``: uniform in the bounds, drawn
    by a hash of each target (rounded to :data:`RESTART_GRID`), ``seed`` and the restart's
    index, so a target's restarts are the same whatever else shares the batch (a score does not
    depend on which other trajectories were solved beside it)."""
    bits = torch.round(target.detach().to(torch.float64) / RESTART_GRID).to(torch.int64)  # (B, 3)
    h = _mix32(torch.full(bits.shape[:-1], int(seed) & _M32, dtype=torch.int64, device=bits.device) + 0x9E3779B9)
    for c in range(bits.shape[-1]):
        for part in (bits[..., c] & _M32, (bits[..., c] >> 32) & _M32):
            h = _mix32(h ^ part)
    j = torch.arange(k * robot.n_q, dtype=torch.int64, device=bits.device) + 1
    u = _mix32(h[..., None] ^ _mix32(j)).reshape(*h.shape, k, robot.n_q)
    u = (u.to(torch.float64) + 0.5) / 2.0 ** 32
    return robot.q_lower + (robot.q_upper - robot.q_lower) * u.to(robot.dtype)


def solve_ik(
    robot: TendonRobot,
    target: Tensor,
    q0: Tensor | None = None,
    *,
    tol: float = 1e-5,
    max_iter: int = 100,
    lam0: float = 1e-2,
    restarts: int = 4,
    seed: int = 0,
    n_nodes: int | None = None,
    jacobian: str = "sensitivity",
    return_jacobian: bool = False,
    q0_tip_jacobian: tuple[Tensor, Tensor] | None = None,
    return_fk: bool = False,
) -> IKResult | tuple:
    """Bounded damped least squares on the tip position.

    Args:
        robot: the robot.
        target: tip targets ``(..., 3)`` (m).
        q0: warm start ``(..., n_q)`` or ``(n_q,)``, projected into the bounds first. Default
            (a cold start): the configuration of :func:`seed_table` (built once per robot) whose
            tip is nearest the target.
        tol: position tolerance (m).
        max_iter: iteration limit per target and start.
        lam0: initial damping (relative to ``diag(JᵀJ)``).
        restarts: targets not reached from ``q0`` are retried from up to this many random
            configurations (:func:`restart_configs`: uniform in the bounds, a function of the
            target and ``seed`` alone, never of the rest of the batch); the best result is kept.
            ``0`` disables restarts (pure local solve from the warm start).
        n_nodes: FK discretization (default: the spec's).
        jacobian: ``"sensitivity"`` (default: forward sensitivities of the FK solution, no
            autograd graph, :mod:`tdcr_torch.robot.sensitivity`) or ``"autograd"`` (one vmapped
            backward through the FK graph: the exact derivative of the discrete FK).
        return_jacobian: also return the tip Jacobian at the solutions ``(..., 3, n_q)`` (mostly
            the one the solve formed anyway; the implicit IK gradient reuses it).
        q0_tip_jacobian: the tip ``(..., 3)`` and Jacobian ``(..., 3, n_q)`` at ``q0`` when known
            (from an earlier solve's ``tip`` and ``return_jacobian``; ``q0`` is then used as given,
            not projected): the solve starts without evaluating them. A training loop that
            re-solves slowly moving targets from their last solutions saves one FK and one
            Jacobian per call.
        return_fk: also return the :class:`~tdcr_torch.robot.FKResult` at the solutions
            (leading dims those of ``target``; ``n_nodes``), the one the solve evaluated where it
            has it (on a backend with a one-call forward: the accepted trials', and one FK for
            the rows no trial moved), else one FK: a caller that needs the backbone at the
            solution (the clearance term of a tracking IK) spares that call.

    Returns:
        :class:`IKResult` with the batch shape of ``target``; ``iterations`` counts all starts.
        With ``return_jacobian``: ``(IKResult, J)``; with ``return_fk`` the FK result last:
        ``(IKResult, fk)`` or ``(IKResult, J, fk)``.
    """
    jacobian = JacobianMode.resolve(jacobian, "jacobian")
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: must be a finite number > 0 (m), got {tol}")
    if int(max_iter) < 1 or int(restarts) < 0:
        raise ValueError(f"max_iter: must be >= 1 and restarts >= 0, got {max_iter}, {restarts}")
    target = _check_target(robot, target)
    S = int(robot.spec.backbone.n_nodes if n_nodes is None else n_nodes)
    with threads_for(target[..., 0].numel() * (2 * S - 1)):  # small batches: one thread
        res, J, fk = _solve_ik(robot, target, q0, tol, max_iter, lam0, restarts, seed, n_nodes, jacobian,
                               return_jacobian, q0_tip_jacobian, return_fk)
    out = (res,) + ((J.reshape(*target.shape[:-1], 3, robot.n_q),) if return_jacobian else ())
    if return_fk:
        if fk is None or target.ndim != 2:
            with torch.no_grad():
                fk = robot.fk(res.q, n_nodes=n_nodes, check_bounds=False)
        out = out + (fk,)
    return out if len(out) > 1 else res


def _refresh_jacobian(robot, q: Tensor, J: Tensor, fresh: Tensor, n_nodes, jacobian) -> None:
    """``J (B, 3, n_q)`` set in place to the tip Jacobian at ``q`` on the rows not ``fresh (B,)``
    (the loop's last accepted step formed no Jacobian there)."""
    if not bool(fresh.all()):
        stale = (~fresh).nonzero()[:, 0]
        J[stale] = (tip_jacobian_sensitivity(robot, q[stale], n_nodes=n_nodes) if jacobian == JacobianMode.SENSITIVITY
                    else tip_jacobian(robot, q[stale], n_nodes=n_nodes))[1]


def warm_step(robot: TendonRobot, x: Tensor, q: Tensor, start: tuple[Tensor, Tensor], tol: float, max_iter: int,
              want_fk: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor, FKResult | None]:
    """One tracking step: ``solve_ik(robot, x, q, tol=tol, max_iter=max_iter, restarts=0,
    return_jacobian=True, q0_tip_jacobian=start, return_fk=want_fk)`` on arguments a tracking
    loop has already checked: targets ``x (B, 3)`` (m), configurations ``q (B, n_q)`` within the
    bounds and ``start = (tip (B, 3), J (B, 3, n_q))`` at them, in the robot's dtype and on its
    device. The same iteration to the last bit, without the per-call checks and result objects
    (a warm single-target solve is mostly its overhead). Returns ``q, tip, error (B,),
    J (B, 3, n_q)`` and, with ``want_fk``, the :class:`~tdcr_torch.robot.FKResult` at ``q``
    (else ``None``)."""
    S = int(robot.spec.backbone.n_nodes)
    with threads_for(x.shape[0] * (2 * S - 1)):
        q, tip, err, _, J, fresh, fk = _lm(robot, x, q.clone(), tol, max_iter, 1e-2, None, JacobianMode.SENSITIVITY,
                                           start, True, want_fk)
        _refresh_jacobian(robot, q, J, fresh, None, JacobianMode.SENSITIVITY)
    if not want_fk:
        return q, tip, err, J, None
    if fk is None:
        with torch.no_grad():
            fk = robot.fk(q, check_bounds=False)
    return q, tip, err, J, fk


def _solve_ik(robot, target, q0, tol, max_iter, lam0, restarts, seed, n_nodes, jacobian,
              want_jacobian: bool = False, start=None, want_fk: bool = False) -> tuple[IKResult, Tensor | None, object]:
    """:func:`solve_ik` on checked arguments; with ``want_jacobian`` also the tip Jacobian at the
    solutions ``(B, 3, n_q)`` (flat batch), mostly the one the solve already formed; last the
    :class:`~tdcr_torch.robot.FKResult` at the solutions (flat batch) where the solve has it,
    else ``None``."""
    batch = target.shape[:-1]
    x = target.reshape(-1, 3)
    B = x.shape[0]
    if q0 is None:
        tq, tt = seed_table(robot)
        q = tq[torch.cdist(x, tt).argmin(1)].clone()
    else:
        q0 = robot.check_q(torch.as_tensor(q0, dtype=robot.dtype, device=robot.device), "q0")
        q = q0.expand(*batch, robot.n_q).reshape(B, robot.n_q).clone()
    if start is not None:
        if q0 is None:
            raise ValueError("q0_tip_jacobian: needs the q0 they were evaluated at")
        tip0 = _check_target(robot, start[0], "q0_tip_jacobian").reshape(B, 3)
        J0 = torch.as_tensor(start[1], dtype=robot.dtype, device=robot.device)
        if J0.shape[-2:] != (3, robot.n_q):
            raise ValueError(f"q0_tip_jacobian: Jacobian of shape (..., 3, {robot.n_q}) expected, got {tuple(J0.shape)}")
        start = (tip0, J0.expand(*batch, 3, robot.n_q).reshape(B, 3, robot.n_q))
    else:
        q = project_q(robot, q.detach())
    q, tip, err, iters, J, fresh, fk = _lm(robot, x, q.detach(), tol, max_iter, lam0, n_nodes, jacobian, start,
                                           want_jacobian, want_fk)
    for r in range(restarts):
        bad = (err > tol).nonzero()[:, 0]
        if bad.numel() == 0:
            break
        qs = restart_configs(robot, x[bad], seed, r + 1)[:, r]
        q2, tip2, err2, it2, J2, fresh2, _ = _lm(robot, x[bad], qs, tol, max_iter, lam0, n_nodes, jacobian,
                                                 final_jacobian=want_jacobian)
        iters[bad] += it2
        better = err2 < err[bad]
        sel = bad[better]
        if sel.numel():
            fk = None  # the FK of the rows replaced is not kept
        q[sel], tip[sel], err[sel] = q2[better], tip2[better], err2[better]
        J[sel], fresh[sel] = J2[better], fresh2[better]
    if want_jacobian:
        _refresh_jacobian(robot, q, J, fresh, n_nodes, jacobian)
    return IKResult(
        q=q.reshape(*batch, robot.n_q),
        tip=tip.reshape(*batch, 3),
        error=err.reshape(batch),
        iterations=iters.reshape(batch),
        converged=(err <= tol).reshape(batch),
    ), (J if want_jacobian else None), fk


def solve_ik_trajectory(
    robot: TendonRobot, targets: Tensor, q0: Tensor | None = None, **kwargs
) -> IKResult:
    """IK along trajectories: ``targets (..., M, 3)`` solved waypoint by waypoint, each
    warm-started from the previous solution (the first from ``q0``). Returns ``(..., M, ...)``."""
    targets = _check_target(robot, targets, "targets")
    if targets.ndim < 2:
        raise ValueError(f"targets: expected shape (..., M, 3), got {tuple(targets.shape)}")
    M = targets.shape[-2]
    batch = targets.shape[:-2]
    if q0 is None:
        q = robot.home(batch)
    else:
        q0 = robot.check_q(torch.as_tensor(q0, dtype=robot.dtype, device=robot.device), "q0")
        q = q0.expand(*batch, robot.n_q)
    outs = []
    for m in range(M):
        res = solve_ik(robot, targets[..., m, :], q, **kwargs)
        outs.append(res)
        q = res.q
    return IKResult(**{f.name: torch.stack([getattr(o, f.name) for o in outs], -2 if f.name in ("q", "tip") else -1)
                       for f in fields(IKResult)})


def implicit_sensitivity(robot: TendonRobot, q: Tensor, *, n_nodes: int | None = None) -> Tensor:
    """``dq*/dx (B, n_q, 3)`` of an IK solution ``q (B, n_q)`` with respect to its tip target, by
    the implicit function theorem, from the forward-sensitivity Jacobian (no autograd graph).

    The robots are redundant (n_q > 3), so the change of ``q`` is the minimum-norm one in the
    metric of each variable's range ``D = diag(robot.q_span)`` (2π for ``β``): ``dq = D_f
    (J D_f)ᵀ (J D_f (J D_f)ᵀ)⁻¹ dx``, ``D_f`` zero for the variables on a bound. That is the
    direction ``solve_ik``'s range-scaled steps follow, and the solve is the 3×3 one in tip space,
    accurate in float32 (the ``n_q × n_q`` normal equations ``JᵀJ`` are not: their null space is
    below float32 resolution). A variable on a bound (a slack tendon at ``τ = 0``, a tendon at
    ``τ_max``, insertion at an end) gets zero sensitivity; ``β`` never sits on a bound. A ridge of
    1e-12 (float64) or 1e-7 (float32) of the trace on the 3×3 system keeps a singular pose finite."""
    return _implicit(robot, q, n_nodes)[0]


def _implicit(robot: TendonRobot, q: Tensor, n_nodes: int | None, J: Tensor | None = None):
    """:func:`implicit_sensitivity` from the Jacobian ``J (B, 3, n_q)`` at ``q`` (computed when
    not given), and that Jacobian."""
    if J is None:
        J = tip_jacobian_sensitivity(robot, q.detach(), n_nodes=n_nodes)[1]
    span = robot.q_span.to(J)
    lo, hi = robot.q_lower, robot.q_upper
    free = ~((q <= lo) | (q >= hi))
    if robot.spec.rotation:
        free[..., -1] = True
    Df = span * free.to(J.dtype)  # (B, n_q)
    JD = J * Df[:, None, :]  # (B, 3, n_q)
    M = JD @ JD.mT  # (B, 3, 3)
    tr = torch.diagonal(M, dim1=-2, dim2=-1).sum(-1)
    ridge = 1e-12 if J.dtype == torch.float64 else 1e-7
    eye = torch.eye(3, dtype=J.dtype, device=J.device)
    # every variable on a bound (JD = 0): no sensitivity at all (any invertible M gives 0)
    M = torch.where((tr > 0)[:, None, None], M + (ridge * tr)[:, None, None] * eye, eye)
    return Df[:, :, None] * (JD.mT @ torch.linalg.inv(M)), J


def implicit_ik(robot: TendonRobot, target: Tensor, q0: Tensor | None = None, *, n_nodes: int | None = None,
                **solve_kwargs) -> tuple[Tensor, Tensor, Tensor]:
    """IK whose solution is differentiable in the target by the implicit function theorem
    (:func:`implicit_sensitivity`), with the executed tip. ``target (B, 3)``, ``q0 (B, n_q)``.

    Returns ``q (B, n_q)`` and ``tip = FK(q) (B, 3)``, both carrying gradients to ``target``
    (``tip``'s by ``J dq``, exact to first order), and the tip Jacobian at the solution
    ``J (B, 3, n_q)`` (no graph). ``solve_kwargs`` go to :func:`solve_ik` (``tol``,
    ``max_iter``, ``restarts``, ``q0_tip_jacobian`` ...). The Jacobian the solve formed is
    reused, so the gradient costs one 3×3 solve per target on top of the solve."""
    with torch.no_grad():
        sol, J = solve_ik(robot, target.detach(), None if q0 is None else q0.detach(), n_nodes=n_nodes,
                          return_jacobian=True, **solve_kwargs)
        dqdx, J = _implicit(robot, sol.q, n_nodes, J)
    dq = (dqdx @ (target - target.detach())[..., None])[..., 0]
    return sol.q + dq, sol.tip + (J @ dq[..., None])[..., 0], J


def ik_unrolled(
    robot: TendonRobot,
    target: Tensor,
    q0: Tensor | None = None,
    *,
    steps: int = 10,
    damping: float = 1e-3,
    backward_mode: str = "unroll",
    n_nodes: int | None = None,
    solve_kwargs: dict | None = None,
    with_tip: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Differentiable IK. ``target (B, 3)``, ``q0 (B, n_q)`` -> ``q (B, n_q)``.

    ``backward_mode`` is ``"unroll"``, ``"truncated"`` or ``"implicit"`` (see the module
    docstring). ``steps`` is the number of recorded damped Gauss–Newton steps (fixed damping
    ``damping`` relative to ``diag(JᵀJ)``, so the map is smooth in its inputs). ``solve_kwargs``
    go to the :func:`solve_ik` of ``"truncated"``/``"implicit"``.

    ``with_tip``: also return the executed tip ``FK(q) (B, 3)``, differentiable. In ``"implicit"``
    mode it is the FK at the solution with the derivative ``J dq`` from the same sensitivity
    Jacobian (exact to first order, no FK graph: ``J dq/dx = J D_f (J D_f)⁺``, the identity for a
    reachable target, the projection onto the directions the free variables can move for one on
    a bound); otherwise one FK with a graph (``grad_mode="unroll"``).

    Cost: ``"implicit"`` is one solve plus a 3×3 tip-space solve per target; ``"unroll"`` and
    ``"truncated"`` record ``K`` Gauss–Newton steps with second derivatives through the unrolled
    strain solve (seconds and gigabytes for a few hundred targets: tests and small batches;
    measured in ``docs/bench/implicit_ik.json`` and the README).
    """
    backward_mode = BackwardMode.resolve(backward_mode, "backward_mode")
    if target.ndim != 2 or target.shape[-1] != 3:
        raise ValueError(f"target: expected shape (B, 3), got {tuple(target.shape)}")
    B = target.shape[0]
    q = robot.home((B,)) if q0 is None else q0
    if backward_mode is BackwardMode.IMPLICIT:
        q, tip, _ = implicit_ik(robot, target, q, n_nodes=n_nodes, **(solve_kwargs or {}))
        return (q, tip) if with_tip else q
    if backward_mode is BackwardMode.TRUNCATED:
        with torch.no_grad():
            sol = solve_ik(robot, target.detach(), q.detach(), n_nodes=n_nodes, **(solve_kwargs or {}))
        q = sol.q
    lam = torch.full((B,), damping, dtype=robot.dtype, device=robot.device)
    for _ in range(steps):
        tip, J = tip_jacobian(robot, q, create_graph=True, n_nodes=n_nodes, grad_mode="unroll")
        q = _lm_step(robot, q, J, target - tip, lam)
    if not with_tip:
        return q
    return q, robot.fk(q, n_nodes=n_nodes, grad_mode="unroll", check_bounds=False).tip
