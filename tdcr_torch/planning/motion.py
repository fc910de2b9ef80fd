"""Executing a plan as one continuous motion, with the body kept out of the tissue.

The paper scores the tips at the M waypoints (:func:`~tdcr_torch.planning.execute.execute_waypoints`,
unchanged); a surgeon runs everything in between. :func:`execute_motion` drives the tip along the
path through the waypoints:

* **the path**: the polyline through the M waypoints (piecewise linear in the tip position),
  each segment cut into the fewest equal steps of at most ``step`` (default 1 mm), per
  trajectory (a trajectory's motion does not depend on the others of its batch: a batch's
  shorter paths hold their last waypoint until the longest ends); the waypoints are steps of
  the motion. With an environment (and ``follow_surface``, the default)
  the path lies on the tissue's surface (:func:`surface_path`: every point projected onto it,
  continuously), so the tip traces over the anatomy through the waypoints' foot points instead
  of cutting chords through a sphere (a waypoint the model put 5 mm inside a sphere is touched
  at the surface); where a step of a segment on the surface exceeds ``step`` (the surface is
  longer than its chord, or the feet jump by less than the bridging threshold), that segment's
  base path is made finer and laid on the surface again, its jumps bridged at the finer step, up
  to ``REFINE_ROUNDS`` times (:func:`surface_motion_path`; the other segments keep their fewest
  steps);
* **the start and the choice**: the motion starts at the given configuration at the first
  waypoint, moved clear of the tissue by the clearance term, and is tracked with the term; where
  its body touches the tissue or it lags the path (its branch runs into a bound: a tendon slack,
  the insertion's end; it is then given up at once, and tracked to the end only where nothing
  else follows), more candidates are tracked: the same start without the term, and, where
  neither follows the path clear of the tissue, the ``start_tracks`` clearest of that start and
  ``start_restarts`` IK solutions to the first waypoint from random configurations (the only
  random restarts of the motion), all in one track, with the term (the same choice as one rank
  at a time, clearest first, for the trajectories none has yet followed clear of the tissue),
  a candidate that lags given up where an earlier round follows; where still none follows the
  path with the body at most 0.5 mm in the
  tissue, the other random starts. Per trajectory the one with the body clearest among those
  that follow the path within ``10 tol`` is kept (the given motion first of equals), else the
  one that lags least: the clearance term never costs tracking. Where the given start keeps the
  body in the tissue both as given and moved clear, neither given motion can be kept over a
  clear one, so the first random rank is tracked first, and where it follows clear it is the
  motion, without tracking the others (:func:`_deep_starts`: the same choice);
* **the standoff**: where the body of every candidate that follows the path stays deeper than
  0.5 mm in the tissue (a model's waypoints can leave the robot no way around an obstacle), the
  whole motion is planned again, candidates included, on the surface offset to the robot's side
  by the first of :data:`STANDOFFS` (0.5, 1, 2 mm) at which one keeps the body out: the tip
  hovers that far above the tissue (:attr:`Motion.standoff`) instead of the body entering it;
  where none does, the motion on the surface is kept (and ``tdcr plan`` reports it);
* **tracking**: every step a local IK solve warm-started from the previous step's configuration
  (no random restarts mid-motion: the configuration stays on its branch), then the step's
  joint change limited to ``max_joint_step`` of each joint's range and its tip's move to
  ``max_tip_step`` (a step that lags the path catches up over the next ones, never in a jump);
* **clearance**: where the body comes within ``clearance.barrier`` of the tissue, the
  redundancy moves it out (:func:`~tdcr_torch.tasks.clearance.keep_clear`: null-space steps on
  the body's depth, the tip re-solved);
* **time**: each step takes the time the demonstrator's joint-rate and tip-speed limits allow
  (:class:`~tdcr_torch.demos.demonstrator.DemonstratorConfig`: ``joint_rate`` of each range per
  second, ``max_tip_speed``).

Batch-first; one IK call per step for the whole batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..robot import TendonRobot
from ..robot.ik import solve_ik, warm_step
from ..robot.sensitivity import tip_jacobian_sensitivity
from ..tasks.clearance import (PENETRATION_LIMIT, ClearanceSettings, DepthBound, body_depths, clearest_start,
                               env_groups, keep_clear)

__all__ = ["ClearanceSettings", "Motion", "motion_path", "surface_path", "surface_motion_path", "execute_motion"]  # ClearanceSettings: tasks.clearance


@dataclass
class Motion:
    """A continuous executed motion, ``T`` steps (``...``: the batch).

    Attributes:
        t: time of each step ``(..., T)`` (s, from 0 at the first waypoint).
        q: configurations ``(..., T, n_q)``.
        tip: executed tips ``(..., T, 3)`` (m), FK of ``q``.
        target: the path's points ``(..., T, 3)`` (m).
        error: ``‖tip − target‖`` ``(..., T)`` (m).
        waypoint_steps: the steps that are the waypoints ``(..., M)``; after the last one the
            motion holds (a batch's shorter paths, until its longest ends).
        penetration: the body's largest penetration at each step, centerline ``(..., T)`` (m),
            ``None`` without an environment; ``tube``: the same for the collision tube.
        clipped: steps whose joint change was limited ``(..., T)`` bool.
        standoff: how far off the tissue's surface the path was laid ``(...)`` (m): 0, or the
            :data:`STANDOFFS` entry of a path that had to be lifted to keep the body out
            (``None`` without an environment).
    """

    t: Tensor
    q: Tensor
    tip: Tensor
    target: Tensor
    error: Tensor
    waypoint_steps: Tensor
    penetration: Tensor | None = None
    tube: Tensor | None = None
    clipped: Tensor | None = None
    standoff: Tensor | None = None

    @property
    def max_tip_step(self) -> Tensor:
        """Largest distance between consecutive executed tips ``(...)`` (m)."""
        return torch.linalg.vector_norm(self.tip[..., 1:, :] - self.tip[..., :-1, :], dim=-1).amax(-1)

    def index(self, i: int) -> "Motion":
        """The motion of batch element ``i``, up to its last waypoint (``T_i`` steps)."""
        e = int(self.waypoint_steps[i, -1]) + 1
        pick = lambda x: None if x is None else x[i, :e]  # noqa: E731
        return Motion(self.t[i, :e], self.q[i, :e], self.tip[i, :e], self.target[i, :e], self.error[i, :e],
                      self.waypoint_steps[i], pick(self.penetration), pick(self.tube), pick(self.clipped),
                      None if self.standoff is None else self.standoff[i])

    def to_dict(self) -> dict:
        """Plain types (SI units) for JSON."""
        out = {"t": self.t.tolist(), "q": self.q.tolist(), "tip": self.tip.tolist(), "target": self.target.tolist(),
               "error": self.error.tolist(), "waypoint_steps": self.waypoint_steps.tolist(),
               "max_tip_step": self.max_tip_step.tolist(), "max_error": self.error.amax(-1).tolist()}
        if self.penetration is not None:
            out["penetration"] = self.penetration.tolist()
            out["tube_penetration"] = self.tube.tolist()
        if self.standoff is not None:
            out["standoff"] = self.standoff.tolist()
        return out


def motion_path(waypoints: Tensor, step: float | Tensor = 1e-3) -> tuple[Tensor, Tensor]:
    """The motion's targets ``(B, T, 3)`` along the polylines through ``waypoints (B, M, 3)``,
    each segment of each row cut into the fewest equal steps of at most ``step`` m (a number,
    one per row ``(B,)`` or one per segment ``(B, M-1)``; a row's path does not depend on the
    others), a row that ends before the longest holding its last waypoint, and the steps that
    are the waypoints ``(B, M)``."""
    B, M = waypoints.shape[:2]
    st = torch.as_tensor(step, dtype=waypoints.dtype).to(waypoints.device)
    if not (st.numel() == 1 or tuple(st.shape) in ((B,), (B, M - 1))) or not bool((st > 0).all()):
        raise ValueError(f"step: must be > 0 (m), one, one per row or one per segment, got {step!r}")
    if M == 1:  # one waypoint: the motion is that point
        return waypoints.clone(), torch.zeros(B, 1, dtype=torch.long)
    st = st.reshape(-1, 1) if st.ndim == 1 or st.numel() == 1 else st
    seg = torch.linalg.vector_norm(waypoints[:, 1:] - waypoints[:, :-1], dim=-1)  # (B, M-1)
    n = torch.clamp(torch.ceil(seg / st.expand(B, M - 1)), min=1).long().cpu()  # steps per segment and row
    idx = torch.cat((torch.zeros(B, 1, dtype=torch.long), torch.cumsum(n, 1)), 1)  # (B, M)
    T = int(idx[:, -1].max()) + 1
    t = torch.arange(T)
    j = (torch.searchsorted(idx.contiguous(), t.expand(B, T).contiguous(), right=True) - 1).clamp(0, M - 2)  # segment
    lo = idx.gather(1, j)
    f = ((t[None] - lo).to(waypoints.dtype) / n.gather(1, j).to(waypoints.dtype)).clamp(max=1.0)
    jd, fd = j.to(waypoints.device), f.to(waypoints.device)
    a = waypoints.gather(1, jd[..., None].expand(B, T, 3))
    b = waypoints.gather(1, (jd + 1)[..., None].expand(B, T, 3))
    path = a + fd[..., None] * (b - a)
    rows = torch.arange(B)[:, None].expand(B, M)
    path[rows, idx] = waypoints  # the waypoints exactly
    last = t[None] > idx[:, -1:]  # after the last waypoint: hold it
    path[last] = waypoints[:, -1:].expand(B, T, 3)[last]
    return path, idx


BRIDGE_ROUNDS = 8  # surface_path: how often a bridged segment is projected onto the surface again
BRIDGE_SETTLED = 0.01  # surface_path: ... until no point moves farther than this fraction of the step
TIP_HALVINGS = 6  # _track: halvings of a step whose tip would move farther than the tip-step limit
REFINE_ROUNDS = 4  # surface_motion_path: finer base paths until no step on the surface is longer than ``step``
#: m: where no candidate motion keeps the body within PENETRATION_LIMIT of the tissue on the
#: surface path, the path is laid this far off the surface instead (the first that does)
STANDOFFS = (5e-4, 1e-3, 2e-3)


class _Standoff:
    """The surface of ``env`` offset by ``d`` (m) to the robot's side, for the path only:
    :meth:`follow` gives ``env``'s foot points moved ``d`` along the normal out of the tissue,
    then, where another part of the tissue is nearer than ``d`` (the crease between two spheres,
    a fold of a mesh), moved along the depth's gradient until it is ``d`` away (Newton steps on
    the signed distance, at most :attr:`ROUNDS`); every other query (the depth, the distance) is
    ``env``'s own."""

    ROUNDS = 32

    def __init__(self, env, d: float):
        self.env, self.d = env, float(d)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def follow(self, p: Tensor, normals: bool = True):
        feet, n = self.env.follow(p, normals=True)
        n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-300)
        inward = self.env.signed_depth(feet + 1e-5 * n) > 0  # the normal's side: out of the tissue
        n = torch.where(inward[..., None], -n, n)
        out = feet + self.d * n
        for _ in range(self.ROUNDS):  # nearer than d to the tissue somewhere else: out to d
            with torch.enable_grad():
                x = out.detach().requires_grad_(True)
                depth = self.env.signed_depth(x)
                (g,) = torch.autograd.grad(depth.sum(), x)
            near = (depth.detach() > -self.d * (1 - 1e-3)).nonzero()[:, 0]
            if near.numel() == 0:
                break
            out = out.clone()
            out[near] = out[near] - (depth.detach()[near] + self.d)[:, None] * g[near]
        return out, (n if normals else None)


def surface_path(path: Tensor, waypoint_steps: Tensor, envs: list, step: float | Tensor) -> Tensor:
    """The motion's targets ``path (B, T, 3)`` (:func:`motion_path`) on the surfaces ``envs``
    (one per row): every point, the waypoints included, replaced by its continuous foot point on
    the surface (:meth:`~tdcr_torch.tasks.geometry.Surface.follow`), so the tip traces over the
    tissue through the waypoints' foot points instead of cutting chords through it. Where the
    foot points of a segment jump (a step longer than ``2 step`` m, or longer than ``step`` and
    1.5 times the segment's median step: the closest point crosses from one part of the surface
    to another, as across the gap between two spheres or over a ridge of a mesh), the jump is
    bridged by the straight line between the feet on either side, projected again until no
    point moves more than ``BRIDGE_SETTLED`` of a step (at most ``BRIDGE_ROUNDS`` times), and the
    segment's polyline of feet is resampled evenly by arc length (its steps stay equal; the
    waypoints' feet stay where they are); a segment whose feet wander off (their polyline
    more than 1.5 times the straight line between its ends) keeps that straight line. ``step``
    (m): a number, one per row ``(B,)`` or one per segment ``(B, M-1)``, as :func:`motion_path`'s.
    A path on a plane through points on it is unchanged. One query per environment."""
    from ..tasks.base import polyline_length, resample_polyline

    out = path.clone()
    B, M = waypoint_steps.shape
    st = torch.as_tensor(step, dtype=torch.float64).cpu()
    st = st.reshape(-1, 1) if st.ndim <= 1 else st
    steps = st.expand(B, max(M - 1, 1)).tolist()
    for b, env in enumerate(envs):
        idx = waypoint_steps[b].tolist()
        feet = env.follow(path[b], normals=False)[0].to(path)
        for j in range(len(idx) - 1):
            lo, hi, step = idx[j], idx[j + 1], steps[b][j]
            seg = feet[lo:hi + 1]
            d = torch.linalg.vector_norm(seg[1:] - seg[:-1], dim=-1) if hi > lo else None
            if d is not None and float(d.max()) > min(2 * step, max(step, 1.5 * float(d.median()))):
                chord = float(torch.linalg.vector_norm(seg[-1] - seg[0]))
                if float(polyline_length(seg)) <= 1.5 * chord + 2 * step:
                    for _ in range(BRIDGE_ROUNDS):  # the bridged polyline's points projected again, bridged again
                        seg = resample_polyline(seg.clone(), hi - lo + 1)
                        again = env.follow(seg, normals=False)[0].to(path)
                        again[0], again[-1] = seg[0], seg[-1]
                        if float(polyline_length(again)) > 1.5 * chord + 2 * step:
                            break
                        settled = float(torch.linalg.vector_norm(again - seg, dim=-1).max()) < BRIDGE_SETTLED * step
                        seg = again
                        if settled:
                            break
                    feet[lo:hi + 1] = resample_polyline(seg.clone(), hi - lo + 1)
                else:
                    f = torch.arange(hi - lo + 1, dtype=path.dtype, device=path.device)[:, None] / (hi - lo)
                    feet[lo:hi + 1] = feet[lo] + f * (feet[hi] - feet[lo])
        out[b] = feet
    return out


def _segment_longest(path: Tensor, waypoint_steps: Tensor) -> Tensor:
    """The longest step of each segment of ``path (B, T, 3)`` between the waypoint steps
    ``(B, M)``: ``(B, M-1)`` float64 on the CPU (0 for a segment of no steps)."""
    B, M = waypoint_steps.shape
    d = torch.linalg.vector_norm(path[:, 1:] - path[:, :-1], dim=-1).double().cpu()  # (B, T-1)
    k = torch.arange(d.shape[1])
    j = torch.searchsorted(waypoint_steps.contiguous(), k.expand(B, -1).contiguous(), right=True) - 1
    inside = j < M - 1  # the steps after the last waypoint hold it
    out = torch.zeros(B, M - 1, dtype=torch.float64)
    return out.scatter_reduce(1, j.clamp(0, M - 2), torch.where(inside, d, torch.zeros_like(d)), "amax")


def surface_motion_path(waypoints: Tensor, envs: list, step: float = 1e-3) -> tuple[Tensor, Tensor]:
    """The motion's targets on the surfaces ``envs`` (one per row) through ``waypoints (B, M, 3)``:
    :func:`motion_path` laid on them by :func:`surface_path`, then, per segment, made finer
    where a step on the surface exceeds ``step`` m (the surface is longer than the chord, or
    its feet jump by less than the bridging threshold), up to ``REFINE_ROUNDS`` times: a
    refined segment's base steps get shorter by the ratio of ``step`` to its longest step (by
    5 % and one step at least), and a segment whose longest step did not shrink with its base's
    (a jump) gets base steps under half of it, so that the next round bridges it. The other
    segments keep their fewest steps. Returns the path ``(B, T, 3)`` and the waypoint steps
    ``(B, M)``."""
    path, wsteps = motion_path(waypoints, step)  # checks step
    B, M = waypoints.shape[:2]
    if M == 1:
        return surface_path(path, wsteps, envs, step), wsteps
    fine = torch.full((B, M - 1), float(step), dtype=torch.float64)  # per segment: its own finer steps
    seg = torch.linalg.vector_norm(waypoints[:, 1:] - waypoints[:, :-1], dim=-1).double().cpu()  # (B, M-1)
    surf = surface_path(path, wsteps, envs, fine)
    prev = None
    for _ in range(REFINE_ROUNDS):
        longest = _segment_longest(surf, wsteps)
        far = longest > step
        if not bool(far.any()):
            break
        n = torch.clamp(torch.ceil(seg / fine), min=1)
        fine = torch.where(far, torch.minimum(fine * torch.clamp(step / longest / 1.02, max=0.95), seg / (n + 0.5)),
                           fine)
        if prev is not None:
            fine = torch.where(far & (longest > 0.98 * prev), torch.minimum(fine, longest / 2.05), fine)
        prev = longest
        base, wsteps = motion_path(waypoints, fine.to(waypoints.dtype))
        surf = surface_path(base, wsteps, envs, fine)  # jumps over twice the finer step are bridged
    return surf, wsteps


def _track(robot, path: Tensor, q: Tensor, envs, settings: ClearanceSettings, tol: float, max_iter: int,
           step_lim: Tensor, use: Tensor | None, tip_lim: float, groups: Tensor | None = None,
           spare: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Track ``path (B, T, 3)`` from ``q (B, n_q)``: per step a local IK solve from the previous
    configuration, the clearance term (with ``envs``, on the rows ``use (B,)``), the joint-step
    limit and the tip-step limit ``tip_lim`` (m: a step whose tip would move farther, as when it
    catches up with the path after lagging, has its joint change halved until it moves at most
    that far, at most ``TIP_HALVINGS`` times).

    With ``groups (B,)`` (the trajectory each row is a candidate motion of) and ``spare (G,)``
    bool (the trajectory has a motion tracked elsewhere that follows its path): a row that lags
    the path by more than ``10 tol`` is given up while another candidate of its trajectory (a row
    that has not lagged, or the spare) still follows it; from then on it holds its configuration.

    Returns the configurations ``(B, T, n_q)``, the limited steps ``(B, T)`` and the rows given
    up ``(B,)``."""
    B = q.shape[0]
    Q, clipped = [q], [torch.zeros(B, dtype=torch.bool)]
    bound = DepthBound(B)  # the environments' queries only where a body may be near the tissue
    tip, J = tip_jacobian_sensitivity(robot, q)  # each step's IK starts from the last one's tip and Jacobian
    lagged = torch.zeros(B, dtype=torch.bool)
    gave_up = torch.zeros(B, dtype=torch.bool)
    live = None  # the rows tracked (None: all)
    term = envs is not None and bool(use.any())
    everywhere = term and bool(use.all())  # the term on every row (the tracked ones need no selection)
    every = torch.arange(B)
    for i in range(1, path.shape[1]):
        ql, tl, Jl, pl = (q, tip, J, path[:, i]) if live is None else (q[live], tip[live], J[live], path[live, i])
        ids = every if live is None else live
        qn, tip_n, _, Jn, fk0 = warm_step(robot, pl, ql, (tl, Jl), tol, max_iter, term)  # solve_ik's, unchecked
        fk = [fk0]
        if term:
            if live is None and everywhere:
                k, r, ek, fkk = every, every, envs, fk[0]
            else:
                k = use[ids].nonzero()[:, 0]  # the rows with the clearance term, among those tracked
                r = ids[k]
                ek, fkk = [envs[j] for j in r.tolist()], (fk[0] if len(k) == len(ids) else fk[0].index(k))
            if len(k):
                qk, tk, Jk = keep_clear(robot, qn[k], pl[k], ek, settings, tol, step_lim, bound, r, fk=fkk,
                                        jacobian=Jn[k])
                moved = (qk != qn[k]).any(-1)
                if bool(moved.any()):  # the rows the term moved: their tip and Jacobian from its re-solves
                    m = k[moved]
                    qn, tip_n, Jn = qn.clone(), tip_n.clone(), Jn.clone()
                    qn[m], tip_n[m], Jn[m] = qk[moved], tk[moved], Jk[moved]
        dq = robot.q_difference(qn, ql)
        over = (dq.abs() / step_lim).amax(-1)
        cut = over > 1
        jump = torch.linalg.vector_norm(tip_n - tl, dim=-1) > tip_lim
        if bool((cut | jump).any()):  # never a jump: the step is limited (its tip error then shows it)
            c = (cut | jump).nonzero()[:, 0]
            qn, tip_n, Jn = qn.clone(), tip_n.clone(), Jn.clone()
            dc = dq[c] / over[c, None].clamp_min(1.0)
            for _ in range(TIP_HALVINGS + 1):  # in the joints, then in the tip: the step halved while its tip jumps
                qc = robot.wrap_q(ql[c] + dc)
                tc, Jc = tip_jacobian_sensitivity(robot, qc)
                far = torch.linalg.vector_norm(tc - tl[c], dim=-1) > tip_lim
                qn[c], tip_n[c], Jn[c] = qc, tc, Jc
                if not bool(far.any()):
                    break
                dc = torch.where(far[:, None], dc / 2, dc)
            cut = cut | jump
        if live is None:
            q, tip, J, cut_all = qn, tip_n, Jn, cut.cpu()
        else:
            q, tip, J = q.clone(), tip.clone(), J.clone()
            q[live], tip[live], J[live] = qn, tip_n, Jn
            cut_all = torch.zeros(B, dtype=torch.bool)
            cut_all[live] = cut.cpu()
        Q.append(q)
        clipped.append(cut_all)
        if groups is not None and bool((lag := torch.linalg.vector_norm(tip_n - pl, dim=-1) > 10 * tol).any()):
            # (a row is given up only on a step where one lags: the followers only ever become fewer)
            lagged[ids] |= lag.cpu()
            follows = spare.clone()
            follows[groups[~lagged & ~gave_up]] = True
            drop = lagged & ~gave_up & follows[groups]
            if bool(drop.any()):
                gave_up |= drop
                live = (~gave_up).nonzero()[:, 0]
                if live.numel() == 0:  # every row given up (each trajectory's spare follows): they hold
                    Q.extend([q] * (path.shape[1] - 1 - i))
                    clipped.extend([torch.zeros(B, dtype=torch.bool)] * (path.shape[1] - 1 - i))
                    break
    return torch.stack(Q, 1), torch.stack(clipped, 1), gave_up


def _readings(robot, Qs: Tensor, envs: list, settings: ClearanceSettings, every: int = 32) -> tuple[Tensor, Tensor]:
    """Centerline and tube penetration ``(B, T)`` of motions ``Qs (B, T, n_q)`` (row ``b`` in
    ``envs[b]``), what :func:`~tdcr_torch.tasks.clearance.body_depths` gives step by step, with
    the environment queried only where a node may be in the tissue: every node at every
    ``every``-th step (and the last), then a node at another step only where its depth bound,
    the nearest queried step's depth plus the node's distance from where it was then (a signed
    distance is 1-Lipschitz, as :class:`~tdcr_torch.tasks.clearance.DepthBound`), exceeds ``−r``
    (r the tube radius). A node left out is at least ``r`` clear, so it adds nothing to either
    reading: the readings are exact."""
    B, T = Qs.shape[:2]
    res = robot.fk(Qs.reshape(-1, robot.n_q), check_bounds=False)
    S = res.positions.shape[-2]
    pos = res.positions.double().reshape(B, T, S, 3)
    s = res.s.double().expand(B * T, S).reshape(B, T, S)
    checked = settings.margins.checked(s)
    radius = settings.tube_radius(robot)
    anchors = torch.unique(torch.cat((torch.arange(0, T, every), torch.tensor([T - 1]))))
    near = anchors[torch.searchsorted(anchors, torch.arange(T)).clamp(max=len(anchors) - 1)]  # a queried step >= t
    before = anchors[(torch.searchsorted(anchors, torch.arange(T), right=True) - 1).clamp(min=0)]  # one <= t
    near = torch.where((near - torch.arange(T)).abs() <= (torch.arange(T) - before).abs(), near, before)
    val = torch.full((B, T, S), -torch.inf, dtype=torch.float64, device=pos.device)
    groups = env_groups(envs)
    for rows in groups:
        r = torch.tensor(rows)
        val[r[:, None], anchors] = envs[rows[0]].signed_depth(pos[r][:, anchors]).to(val)
    bound = val[:, near] + torch.linalg.vector_norm(pos - pos[:, near], dim=-1)
    is_anchor = torch.zeros(T, dtype=torch.bool)
    is_anchor[anchors] = True
    ask = checked & (bound > -radius) & ~is_anchor[None, :, None]
    val = torch.where(is_anchor[None, :, None], val, bound)
    for rows in groups:
        r = torch.tensor(rows)
        m = torch.zeros_like(ask)
        m[r] = ask[r]
        if bool(m.any()):
            val[m] = envs[rows[0]].signed_depth(pos[m]).to(val)
    top = torch.where(checked, val, torch.full_like(val, -torch.inf)).amax(-1)
    return top.clamp_min(0.0).to(Qs), (top + radius).clamp_min(0.0).to(Qs)


def _candidates(robot, path: Tensor, q: Tensor, err0: Tensor, need: Tensor, given: tuple, given_gone: Tensor,
                q_clear: Tensor, envs: list, settings: ClearanceSettings, tol: float, max_iter: int, step_lim: Tensor,
                tip_lim: float, start_restarts: int, start_tracks: int, seed: int) -> tuple:
    """The motions of the trajectories ``need`` chosen among candidates: the given motion
    ``given = (Q, clipped, tip, err, pen, tube)`` (all ``B`` rows: the start ``q (B, n_q)`` at the
    first waypoint, reached with error ``err0 (B,)``, moved clear as ``q_clear (B, n_q)`` and
    tracked with the clearance term; ``given_gone (B,)``: the rows given up where they lagged the
    path), the same start tracked without the term, and the ``start_tracks`` clearest of that
    start and ``start_restarts`` random-start IK solutions at the first waypoint
    (:func:`~tdcr_torch.tasks.clearance.clearest_start`), tracked with the term.
    Per trajectory the candidate with the body clearest among those that follow the path within
    ``10 tol`` is kept (the first of equals, in that order), else the one that lags least: the
    term never costs tracking. The candidates are tracked in rounds, the random starts' ranks
    in one round for every trajectory whose given motions touch the tissue or lag (the choice is
    that of one rank at a time, clearest first, for the trajectories not yet clear: a candidate
    that follows the path clear of the tissue is the first of the clearest, so no later rank is
    kept over it; one round of all ranks takes the steps of one motion; a rank that is the given
    start is not tracked again: its motion is the given motion, which comes first), and a
    candidate that lags is given up while a candidate of an earlier round follows its path (it
    could not be kept); a given motion that was given up is tracked to the end where the motion
    without the term lags too. Where after those no candidate follows the path with the body at most
    :data:`~tdcr_torch.tasks.clearance.PENETRATION_LIMIT` in the tissue, the other random starts
    that reach the first waypoint are tracked too, each given up as soon as it lags (the
    clearest starts can all lie on one branch that ends at a bound). Returns ``given`` with the
    rows ``need`` replaced."""
    n, nb = need.tolist(), len(need)
    ev = [envs[j] for j in n]
    pn = path[need]
    blocks = [tuple(x[need] for x in given) + (~given_gone[need],)]  # (Q, C, X, E, P, T, tracked)

    def track(parts: list, term: bool = True, clear_start: bool = True, only_followers: bool = False,
              into: int | None = None) -> None:
        # parts: (rows, starts) pairs, rows indices into need and starts (len(rows), n_q): one
        # block per pair (or the rows of block ``into``), all tracked at once, each candidate for
        # itself (a candidate is given up only where one of an earlier block follows its path, as
        # if the pairs were tracked one after the other); term: with the clearance term, from
        # starts moved clear first (clear_start); only_followers: every lagging candidate is given up
        rows_c = torch.cat([r for r, _ in parts])
        qc = torch.cat([x for _, x in parts])
        env_c = [ev[j] for j in rows_c.tolist()]
        pc = pn[rows_c]
        if term and clear_start:
            qc = keep_clear(robot, qc, pc[:, 0], env_c, settings, tol, step_lim)
        follows = torch.full((nb,), only_followers)
        for b in blocks:  # a trajectory with a motion that follows its path can give its lagging candidates up
            follows |= b[6] & (b[3].amax(-1) <= 10 * tol)
        n = len(rows_c)
        Qc, cc, gone = _track(robot, pc, qc, env_c, settings, tol, max_iter, step_lim,
                              torch.full((n,), term, dtype=torch.bool), tip_lim, torch.arange(n), follows[rows_c])
        tc = robot.fk(Qc, check_bounds=False).tip
        ec = torch.linalg.vector_norm(tc - pc, dim=-1)
        pc_, tb_ = _readings(robot, Qc, env_c, settings)
        at = 0
        for rows, _ in parts:
            sl = slice(at, at + len(rows))
            at += len(rows)
            if into is None:
                blk = [x.clone() for x in blocks[0][:6]] + [torch.zeros(nb, dtype=torch.bool)]
            else:
                blk = list(blocks[into])
            for x, v in zip(blk, (Qc, cc, tc, ec, pc_, tb_)):
                x[rows] = v[sl]
            blk[6][rows] = ~gone[sl]
            if into is None:
                blocks.append(tuple(blk))
            else:
                blocks[into] = tuple(blk)

    def best() -> tuple[Tensor, Tensor]:
        E = torch.stack([b[3].amax(-1) for b in blocks])  # (K, nb)
        P = torch.stack([b[4].amax(-1) for b in blocks])
        tracked = torch.stack([b[6] for b in blocks])
        score = torch.where(E <= 10 * tol, P, E + 1.0)  # reached first
        score = torch.where(tracked, score, torch.full_like(score, torch.inf))
        pick = score.argmin(0)  # the first of equals
        return pick, score[pick, torch.arange(nb)]

    every = torch.arange(nb)
    track([(every, q[need])], term=False)  # the given start without the term
    again = (~blocks[0][6] & (blocks[1][3].amax(-1) > 10 * tol)).nonzero()[:, 0]
    if again.numel():  # the given motion was given up where it lagged, but the one without the term lags too
        track([(again, q_clear[need][again])], clear_start=False, into=0)  # tracked to the end after all
    pick, score = best()
    rest = (score > 0).nonzero()[:, 0]  # still touching (> 0) or lagging (>= 1)
    if rest.numel() and start_restarts > 0 and start_tracks > 0:
        r = need[rest]
        cands = clearest_start(robot, path[r, 0], q[r], err0[r], [ev[j] for j in rest.tolist()], settings, tol,
                               start_restarts, seed, k=start_restarts + 1)  # all of them, clearest first
        # the ranks, all at once: the same choice as one rank at a time, each for the trajectories
        # not yet clear (a clear follower is the first of the clearest, so a later rank's motion
        # is never kept over it), with the steps of one motion instead of start_tracks
        parts = []
        for j in range(min(start_tracks, cands.shape[1])):
            cj = cands[:, j]
            new = ~(cj == q[r]).all(-1)  # the given start again: the given motion again, not tracked
            if bool(new.any()):
                parts.append((rest[new], cj[new]))
        if parts:
            track(parts)
        pick, score = best()
        # the last round: where no candidate follows the path with the body out of the tissue (all
        # of them on branches that end at a bound, or deeper than PENETRATION_LIMIT), the other
        # random starts that reach the first waypoint; a lagging one is given up at once (the
        # earlier rounds hold the motions that lag least)
        late = cands[:, start_tracks:]
        if late.shape[1]:
            reach = torch.linalg.vector_norm(robot.fk(late.reshape(-1, late.shape[-1]), check_bounds=False).tip
                                             .reshape(*late.shape[:2], 3) - path[r, None, 0], dim=-1) <= 10 * tol
            fresh = ~(late == q[r, None]).all(-1)  # not the given start again
            again = (score[rest] > PENETRATION_LIMIT) & (reach & fresh).any(-1)
            if bool(again.any()):
                use = (reach & fresh)[again].any(0)  # the ranks some trajectory can use (the others lag at once)
                track([(rest[again], x) for x in late[again][:, use].unbind(1)], only_followers=True)
                pick, _ = best()
    ar = torch.arange(nb)
    out = []
    for i, x in enumerate(given):
        x = x.clone()
        x[need] = torch.stack([b[i] for b in blocks])[pick, ar]
        out.append(x)
    return tuple(out)


#: a start whose body is deeper than this (m, centerline) in the tissue is certainly in it: above
#: the rounding of one FK against another of a different batch
DEEP = 1e-9


def _deep_starts(robot, path: Tensor, q: Tensor, q_clear: Tensor, err0: Tensor, envs: list,
                 settings: ClearanceSettings, tol: float, max_iter: int, step_lim: Tensor, tip_lim: float,
                 start_restarts: int, seed: int) -> tuple[Tensor, tuple]:
    """The trajectories whose motion is the clearest random start's, known before the given
    motions are tracked: where the given start moved clear (``q_clear (B, n_q)``) and the given
    start ``q (B, n_q)`` both keep the body's centerline more than :data:`DEEP` in the tissue,
    neither given motion can have the body clear (a motion's reading includes its start), so
    the candidate search of :func:`_candidates` is certain to run and to keep its first random
    rank wherever that one follows the path with the body clear (no candidate before it scores
    0). That rank is tracked first here, as there (the same start moved clear, the clearance
    term, given up as soon as it lags): the rows where it follows clear are done, with exactly
    the motion the full search keeps, and the two given motions are never tracked (where the
    given start itself ranks first, nothing is tracked here). Returns
    ``done (B,)`` bool and the done rows' ``(Q (D, T, n_q), clipped (D, T))``; the other rows
    are searched as before (their first rank tracked again there)."""
    B = q.shape[0]
    none = (torch.zeros(B, dtype=torch.bool), ())
    cen = body_depths(robot, q_clear, envs, settings)[0]
    deep = (cen > DEEP).cpu()
    if not bool(deep.any()):
        return none
    d = deep.nonzero()[:, 0]
    deep[d] = (body_depths(robot, q[d], [envs[j] for j in d.tolist()], settings)[0] > DEEP).cpu()
    d = deep.nonzero()[:, 0]
    if d.numel() == 0:
        return none
    start = clearest_start(robot, path[d, 0], q[d], err0[d], [envs[j] for j in d.tolist()], settings, tol,
                           start_restarts, seed, k=1)[:, 0]
    other = ~(start == q[d]).all(-1)  # the given start ranks first: its motion is the given one, not clear
    d, start = d[other.cpu()], start[other]
    if d.numel() == 0:
        return none
    ev = [envs[j] for j in d.tolist()]
    pd = path[d]
    start = keep_clear(robot, start, pd[:, 0], ev, settings, tol, step_lim)
    n = len(d)
    Q, clipped, gone = _track(robot, pd, start, ev, settings, tol, max_iter, step_lim, torch.ones(n, dtype=torch.bool),
                              tip_lim, torch.arange(n), torch.ones(n, dtype=torch.bool))
    err = torch.linalg.vector_norm(robot.fk(Q, check_bounds=False).tip - pd, dim=-1).amax(-1)
    pen, _ = _readings(robot, Q, ev, settings)
    clear = (err <= 10 * tol) & (pen.amax(-1) == 0) & ~gone.to(err.device)
    done = torch.zeros(B, dtype=torch.bool)
    done[d[clear.cpu()]] = True
    return done, (Q[clear], clipped[clear])


@torch.no_grad()
def execute_motion(robot: TendonRobot, waypoints: Tensor, q_start: Tensor, *, environment=None, step: float = 1e-3,
                   tol: float = 1e-5, max_iter: int = 20, max_joint_step: float = 0.05, max_tip_step: float | None = None,
                   clearance: ClearanceSettings | None = ClearanceSettings(), start_restarts: int = 16,
                   start_tracks: int = 4, seed: int = 0,
                   joint_rate: float = 0.4, max_tip_speed: float = 0.05, follow_surface: bool = True,
                   standoffs: tuple = STANDOFFS) -> Motion:
    """Execute ``waypoints (B, M, 3)`` as a continuous motion from ``q_start (B, n_q)`` (the
    configuration at the first waypoint).

    Args:
        environment: the tissue of each trajectory: one :class:`~tdcr_torch.tasks.geometry.Surface`
            or a list of ``B``; ``None``: no clearance term and no penetration reading.
        step: the largest step of the path (m).
        tol, max_iter: each step's IK tolerance (m) and iteration limit.
        max_joint_step: the largest change of a joint per step, as a fraction of its range.
        max_tip_step: the largest tip move of a step (m; default ``1.5 step``): a step that would
            move the tip farther (catching up after lagging the path) is shortened in the joints,
            and the motion catches up over the next steps.
        clearance: the clearance term (:class:`ClearanceSettings`; ``None``: off, readings kept).
        start_restarts, seed: the random start configurations tried at the first waypoint (with an
            environment, for a motion whose body touches the tissue or that lags the path; drawn
            from ``seed``).
        start_tracks: how many of them (the clearest at the first waypoint) are tracked as
            candidate motions beside the given start.
        joint_rate, max_tip_speed: the time of a step (fraction of each joint's range per second;
            m/s), the demonstrator's defaults.
        follow_surface: with an environment, the path lies on its surface (:func:`surface_path`);
            ``False``: the straight polyline through the waypoints themselves.
        standoffs: with the clearance term on a surface path, the offsets (m, increasing) the
            path of a trajectory is laid at, off the surface to the robot's side, where no
            candidate motion keeps the body within
            :data:`~tdcr_torch.tasks.clearance.PENETRATION_LIMIT` of the tissue while following
            the path: the first at which one does is kept (the tip then hovers that far above
            the tissue; :attr:`Motion.standoff`), else the motion on the surface. ``()``: never.

    Returns:
        :class:`Motion` (batch ``B``).
    """
    W = waypoints.detach().to(dtype=robot.dtype, device=robot.device)
    if W.ndim != 3 or W.shape[-1] != 3 or W.shape[1] < 1:
        raise ValueError(f"waypoints: expected (B, M, 3), got {tuple(W.shape)}")
    B = W.shape[0]
    envs = None if environment is None else (list(environment) if isinstance(environment, (list, tuple))
                                             else [environment] * B)
    if envs is not None and len(envs) != B:
        raise ValueError(f"environment: expected one surface or {B}, got {len(envs)}")
    if envs is not None and follow_surface:
        path, wsteps = surface_motion_path(W, envs, step)
    else:
        path, wsteps = motion_path(W, step)
    span = robot.q_span
    step_lim = max_joint_step * span
    if max_tip_step is None:
        max_tip_step = 1.5 * step
    if not max_tip_step > 0:
        raise ValueError(f"max_tip_step: must be > 0 (m), got {max_tip_step!r}")
    if start_tracks < 0 or start_restarts < 0:
        raise ValueError(f"start_tracks, start_restarts: must be >= 0, got {start_tracks}, {start_restarts}")
    standoffs = tuple(standoffs)
    if not all(isinstance(d, (int, float)) and d > 0 for d in standoffs) or list(standoffs) != sorted(standoffs):
        raise ValueError(f"standoffs: expected increasing numbers > 0 (m), got {standoffs!r}")
    settings = clearance if clearance is not None else ClearanceSettings(iterations=0)
    q = robot.wrap_q(q_start.detach().to(dtype=robot.dtype, device=robot.device))
    first = solve_ik(robot, path[:, 0], q, tol=tol, max_iter=max_iter, restarts=0)
    q = first.q
    term = envs is not None and settings.iterations > 0
    done = torch.zeros(B, dtype=torch.bool)
    if term:  # from the start moved clear, with the clearance term; given up where it lags the path
        q_clear = keep_clear(robot, q, path[:, 0], envs, settings, tol, step_lim)
        if start_restarts > 0 and start_tracks > 0:
            done, early = _deep_starts(robot, path, q, q_clear, first.error, envs, settings, tol, max_iter, step_lim,
                                       max_tip_step, start_restarts, seed)
        rows = (~done).nonzero()[:, 0]
        given = lambda r: _track(robot, path[r], q_clear[r], [envs[j] for j in r.tolist()], settings, tol,  # noqa: E731
                                 max_iter, step_lim, torch.ones(len(r), dtype=torch.bool), max_tip_step,
                                 torch.arange(len(r)), torch.ones(len(r), dtype=torch.bool))
        if not bool(done.any()):  # most plans: every row's given motion
            Qs, clipped, gone = given(rows)
        else:
            Qs = q.new_zeros(B, path.shape[1], q.shape[-1])
            clipped = torch.zeros(B, path.shape[1], dtype=torch.bool)
            gone = torch.zeros(B, dtype=torch.bool)
            Qs[done], clipped[done] = early[0], early[1]
            if rows.numel():
                Qs[rows], clipped[rows], gone[rows] = given(rows)
    else:
        Qs, clipped, gone = _track(robot, path, q, None, settings, tol, max_iter, step_lim, None, max_tip_step)
    tip = robot.fk(Qs, check_bounds=False).tip
    err = torch.linalg.vector_norm(tip - path, dim=-1)
    pen = tube = None
    if envs is not None:
        pen, tube = _readings(robot, Qs, envs, settings)
    if term:
        need = (((tube.amax(-1) > 0) | (err.amax(-1) > 10 * tol) | gone) & ~done).nonzero()[:, 0]
        if need.numel():
            # the body touches the tissue, or the motion lags the path (its branch ends at a bound):
            # more candidate motions, the best of which is kept per trajectory
            Qs, clipped, tip, err, pen, tube = _candidates(
                robot, path, q, first.error, need, (Qs, clipped, tip, err, pen, tube), gone, q_clear, envs, settings,
                tol, max_iter, step_lim, max_tip_step, start_restarts, start_tracks, seed)
    standoff = None if envs is None else torch.zeros(B, dtype=robot.dtype, device=robot.device)
    if term and follow_surface and len(standoffs):
        # the body stays in the tissue on every candidate that follows the path: the same motion
        # planned on the surface lifted off the tissue, at the smallest standoff that keeps it out
        rows = ((pen.amax(-1) > PENETRATION_LIMIT) & (err.amax(-1) <= 10 * tol)).nonzero()[:, 0]
        for d in standoffs:
            if rows.numel() == 0:
                break
            sub = execute_motion(robot, W[rows], q_start[rows], environment=[_Standoff(envs[j], d) for j in rows.tolist()],
                                 step=step, tol=tol, max_iter=max_iter, max_joint_step=max_joint_step,
                                 max_tip_step=max_tip_step, clearance=clearance, start_restarts=start_restarts,
                                 start_tracks=start_tracks, seed=seed, joint_rate=joint_rate,
                                 max_tip_speed=max_tip_speed, standoffs=())
            ok = (sub.penetration.amax(-1) <= PENETRATION_LIMIT) & (sub.error.amax(-1) <= 10 * tol)
            if bool(ok.any()):
                T = max(Qs.shape[1], sub.q.shape[1])
                Qs, clipped, tip, path, err, pen, tube = (_hold(x, T) for x in (Qs, clipped, tip, path, err, pen, tube))
                fields = (sub.q, sub.clipped, sub.tip, sub.target, sub.error, sub.penetration, sub.tube)
                r, o = rows[ok.cpu()], ok.nonzero()[:, 0]
                for x, v in zip((Qs, clipped, tip, path, err, pen, tube), fields):
                    x[r.to(x.device)] = _hold(v[o.to(v.device)], T)
                wsteps = wsteps.clone()
                wsteps[r] = sub.waypoint_steps[o.cpu()]
                standoff[r] = d
            rows = rows[~ok.cpu()]
    # time: the slower of the joint-rate and tip-speed limits, per step
    dqs = robot.q_difference(Qs[:, 1:], Qs[:, :-1]).abs() / (joint_rate * span)
    dts = torch.maximum(dqs.amax(-1), torch.linalg.vector_norm(tip[:, 1:] - tip[:, :-1], dim=-1) / max_tip_speed)
    t = torch.cat((torch.zeros(B, 1, dtype=tip.dtype, device=tip.device), torch.cumsum(dts, -1)), -1)
    return Motion(t=t, q=Qs, tip=tip, target=path, error=err, waypoint_steps=wsteps, penetration=pen, tube=tube,
                  clipped=clipped, standoff=standoff)


def _hold(x: Tensor, T: int) -> Tensor:
    """``x (B, T0, ...)`` held at its last step until ``T`` steps (a copy when longer)."""
    if x.shape[1] >= T:
        return x
    return torch.cat((x, x[:, -1:].expand(x.shape[0], T - x.shape[1], *x.shape[2:])), 1)
