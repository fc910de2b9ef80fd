"""The robot's body against the task's tissue: how deep the backbone reaches into it.

The environment's clearance query (:meth:`~tdcr_torch.tasks.geometry.Surface.signed_depth`: the
depth of a point in the tissue, positive behind the plane, inside a sphere, outside an anatomy's
cavity) evaluated at the backbone nodes of FK, over the part of the body that must stay clear:
from :attr:`BodyMargins.base` past the base (the entry port, where the body meets the tissue
by design) to :attr:`BodyMargins.tip` before the tip (the tip works on the surface and may touch
it). Two readings: the centerline's, and a tube of the spec's ``collision_radius`` (0 when
unset) about it. Differentiable in ``q`` through the FK operators and the query's gradient.

:func:`keep_clear` is the clearance term of a tracking IK (the planner's motion, the scripted
demonstrator): the redundancy moves the body out of the tissue while the tip stays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["BodyMargins", "BodyPenetration", "body_penetration", "PENETRATION_LIMIT", "ClearanceSettings",
           "env_groups", "body_depths", "DepthBound", "keep_clear", "clearest_start"]

PENETRATION_LIMIT = 5e-4  # m: a body deeper than this in the tissue counts as penetrating


@dataclass(frozen=True)
class BodyMargins:
    """The ends of the body that are not checked (m of exposed arc length): ``base`` past the
    base (default 1 cm, the entry port) and ``tip`` before the tip (default 5 mm: the tip may
    touch the tissue it works on)."""

    base: float = 0.01
    tip: float = 0.005

    def __post_init__(self):
        for k in ("base", "tip"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and v >= 0 and v == v):
                raise ValueError(f"margins.{k}: must be a length >= 0 (m), got {v!r}")

    def checked(self, s: Tensor) -> Tensor:
        """Which nodes of exposed arc lengths ``s (..., S)`` (m) are checked: from ``base`` past the
        base to ``tip`` before the tip (bool, the shape of ``s``)."""
        return (s >= self.base) & (s <= s[..., -1:] - self.tip)


def env_groups(envs: list) -> list[list[int]]:
    """The rows of ``envs`` (one environment per row) grouped by environment object, in order of
    first appearance: one depth query per group."""
    groups: dict[int, list[int]] = {}
    for b, e in enumerate(envs):
        groups.setdefault(id(e), []).append(b)
    return list(groups.values())


@dataclass
class BodyPenetration:
    """``depth (..., S)``: signed depth of every backbone node in the tissue (m; negative: clear
    by that much), ``checked (..., S)`` bool: the nodes within the margins, ``centerline (...)``
    and ``tube (...)``: the largest penetration of the checked nodes (m, ≥ 0) for the centerline
    and for a tube of ``radius`` (m) about it, ``s (..., S)``: the nodes' exposed arc length (m),
    ``worst (...)`` int: the node of the centerline's largest depth."""

    depth: Tensor
    checked: Tensor
    centerline: Tensor
    tube: Tensor
    radius: float
    s: Tensor
    worst: Tensor
    top: Tensor | None = None  # the checked nodes' largest signed depth (...) (m; -inf when none is checked)


def body_penetration(robot, q: Tensor, env, *, radius: float | None = None, margins: BodyMargins = BodyMargins(),
                     fk=None, n_nodes: int | None = None) -> BodyPenetration:
    """The body's penetration into the tissue of ``env`` (a :class:`~tdcr_torch.tasks.geometry.Surface`)
    for configurations ``q (..., n_q)``.

    Args:
        robot: the :class:`~tdcr_torch.robot.TendonRobot`.
        q: configurations; with ``requires_grad`` the result is differentiable in them.
        env: the task's environment for the context (``task.environment(kappa)``).
        radius: the tube radius (m); default the spec's ``collision_radius``, 0 when unset.
        margins: the ends of the body not checked (:class:`BodyMargins`).
        fk: an :class:`~tdcr_torch.robot.FKResult` of ``q`` to reuse.
        n_nodes: FK nodes (default: the spec's).
    """
    if radius is None:
        radius = float(robot.spec.collision_radius or 0.0)
    if not (radius >= 0):
        raise ValueError(f"radius: must be >= 0 (m), got {radius!r}")
    res = robot.fk(q, n_nodes=n_nodes, check_bounds=False) if fk is None else fk
    depth = env.signed_depth(res.positions.double())  # (..., S)
    s = res.s.double()
    checked = margins.checked(s)
    masked = torch.where(checked, depth, torch.full_like(depth, -torch.inf))
    top, worst = masked.max(-1)
    none = ~checked.any(-1)
    top = torch.where(none, torch.full_like(top, -torch.inf), top)
    return BodyPenetration(depth=depth, checked=checked, centerline=top.clamp_min(0.0),
                           tube=(top + radius).clamp_min(0.0), radius=radius, s=s, worst=worst,
                           top=top)


@dataclass(frozen=True)
class ClearanceSettings:
    """The clearance term of a tracking IK (:func:`keep_clear`).

    Attributes:
        barrier: the body is moved where its depth in the tissue (tube) exceeds ``−barrier`` (m):
            it is kept at least this far clear where the redundancy allows.
        iterations: null-space steps per motion step at most.
        ik_iterations: LM iterations re-solving the tip after each null-space step.
        margins: the ends of the body not checked (:class:`~tdcr_torch.tasks.clearance.BodyMargins`).
        radius: the tube radius (m; ``None``: the spec's ``collision_radius``, 0 when unset).
    """

    barrier: float = 2e-4
    iterations: int = 3
    ik_iterations: int = 5
    margins: BodyMargins = field(default_factory=BodyMargins)
    radius: float | None = None

    def tube_radius(self, robot) -> float:
        """The tube radius (m): ``radius``, or the robot spec's ``collision_radius`` (0 when unset)."""
        return float(robot.spec.collision_radius or 0.0) if self.radius is None else float(self.radius)


def body_depths(robot, q: Tensor, envs: list, settings: ClearanceSettings):
    """Centerline and tube penetration ``(B,)`` (m) and the tube's signed largest depth ``(B,)``
    (m, negative: clear by that much) of configurations ``q (B, n_q)`` (differentiable), for one
    environment per row ``envs`` (rows sharing an environment object are evaluated together)."""
    B = q.shape[0]
    cen = q.new_zeros(B)
    tube = q.new_zeros(B)
    top = q.new_zeros(B)
    parts = []
    for rows in env_groups(envs):
        r = torch.tensor(rows)
        pen = body_penetration(robot, q[r], envs[rows[0]], radius=settings.radius, margins=settings.margins)
        signed = pen.top + pen.radius
        parts.append((r, pen.centerline, pen.tube, signed))
    for r, c, t, s in parts:
        cen = cen.index_copy(0, r, c.to(q))
        tube = tube.index_copy(0, r, t.to(q))
        top = top.index_copy(0, r, s.to(q))
    return cen, tube, top


class DepthBound:
    """An upper bound on the body's depth in the tissue that spares a tracking IK the
    environment's query where the body is known to be clear.

    A signed distance is 1-Lipschitz: a node whose depth was ``d`` (m) at position ``p`` has
    depth at most ``d + |p' − p|`` at ``p'``. The bound keeps, per row and node, the position and
    depth of the node's last query; a row whose bound stays at or below ``−barrier`` on every
    checked node is clear without a query, and of a row that may not be, only the nodes whose
    bound exceeds it need one (exact, not an approximation; on an open mesh, as the pleural
    cavity at its entry, the winding number's sign is Lipschitz away from the opening, which the
    base margin excludes). Rows are the tracking IK's rows, in a fixed order; a row's first query
    covers all its nodes.
    """

    def __init__(self, n_rows: int):
        self.positions: Tensor | None = None  # (B, S, 3) m, of each node's last query
        self.depth: Tensor | None = None  # (B, S) m, signed
        self.known = torch.zeros(n_rows, dtype=torch.bool)

    def node_bounds(self, ids: Tensor, positions: Tensor) -> Tensor:
        """``(R, S)``: the upper bound on the signed depth (m) of each node of rows ``ids (R,)``,
        now at ``positions (R, S, 3)``; ``+inf`` for a row not queried yet."""
        if self.positions is None or self.positions.shape[1:] != positions.shape[1:]:
            return torch.full(positions.shape[:2], torch.inf, dtype=positions.dtype, device=positions.device)
        bound = self.depth[ids] + torch.linalg.vector_norm(positions - self.positions[ids], dim=-1)
        return torch.where(self.known[ids].to(bound.device)[:, None], bound, torch.full_like(bound, torch.inf))

    def clear_rows(self, ids: Tensor, positions: Tensor, checked: Tensor, barrier: float) -> Tensor:
        """``(R,)`` bool: which rows ``ids (R,)``, now with nodes at ``positions (R, S, 3)``, are
        certainly at least ``barrier`` (m) clear on their ``checked (R, S)`` nodes."""
        bound = torch.where(checked, self.node_bounds(ids, positions), -torch.inf)
        return (bound.amax(-1) <= -barrier).cpu()

    def update(self, rows: Tensor, positions: Tensor, depth: Tensor, nodes: Tensor | None = None) -> None:
        """Record the query of ``rows (R,)``: their nodes ``positions (R, S, 3)`` and signed
        ``depth (R, S)``; with ``nodes (R, S)`` bool, of those nodes only (a row not queried
        before must have all)."""
        if self.positions is None or self.positions.shape[1:] != positions.shape[1:]:
            B = self.known.shape[0]
            self.positions = positions.new_zeros(B, *positions.shape[1:])
            self.depth = depth.new_zeros(B, depth.shape[-1])
            self.known[:] = False
        rows = rows.cpu()
        if nodes is None:
            self.positions[rows] = positions.detach()
            self.depth[rows] = depth.detach()
        else:
            r = rows.to(nodes.device)[:, None].expand_as(nodes)[nodes]
            j = torch.arange(nodes.shape[1], device=nodes.device)[None].expand_as(nodes)[nodes]
            self.positions[r, j] = positions.detach()[nodes]
            self.depth[r, j] = depth.detach()[nodes]
        self.known[rows] = True


def _near_rows(robot, q: Tensor, envs: list, settings: ClearanceSettings, bound: DepthBound | None,
               rows: Tensor | None, fk=None) -> tuple[Tensor, Tensor, Tensor]:
    """The rows of ``q (B, n_q)`` whose body (tube) comes within ``settings.barrier`` of the
    tissue, their tube's signed largest depth (m) and its node ``(A,)``. With ``bound`` (the
    rows' :class:`DepthBound`, indexed by ``rows (B,)``), the environment is queried only at the
    nodes whose bound exceeds ``−barrier − radius`` (a row's first query at all of them): the
    nodes left out cannot be the largest depth of a returned row, so the result equals the full
    query's (:func:`body_depths`). ``fk``: the FK result of ``q``, if known."""
    res = robot.fk(q, check_bounds=False) if fk is None else fk
    radius = settings.tube_radius(robot)
    pos = res.positions.double()
    checked = settings.margins.checked(res.s.double()).expand(q.shape[0], -1)
    if bound is None:
        nodes = torch.ones_like(checked)
        val = torch.full(checked.shape, -torch.inf, dtype=torch.float64, device=pos.device)
    else:
        ids = torch.arange(q.shape[0]) if rows is None else rows.cpu()
        val = bound.node_bounds(ids, pos)
        first = torch.isinf(val)  # rows not queried before: every node
        nodes = first | (checked & (val > -(settings.barrier + radius)))
    ask = nodes.any(-1).nonzero()[:, 0]
    if ask.numel() == 0:
        e = ask.new_zeros(0)
        return e, q.new_zeros(0), e
    al = ask.tolist()
    if len(al) < q.shape[0]:
        pos, val, nodes, checked = pos[ask], val[ask], nodes[ask], checked[ask]
    groups = env_groups([envs[b] for b in al])
    for js in groups:
        m = nodes
        if len(groups) > 1:
            m = torch.zeros_like(nodes)
            m[torch.tensor(js)] = nodes[torch.tensor(js)]
        val[m] = envs[al[js[0]]].signed_depth(pos[m]).to(val)
    if bound is not None:
        bound.update(ids[ask], pos, val, nodes)
    top, worst = torch.where(checked, val, torch.full_like(val, -torch.inf)).max(-1)
    top = top + radius
    near = top > -settings.barrier
    return ask[near], top[near].to(q), worst[near]


def keep_clear(robot, q: Tensor, x: Tensor, envs: list, settings: ClearanceSettings, tol: float,
               step_lim: Tensor, bound: DepthBound | None = None, rows: Tensor | None = None, fk=None,
               jacobian: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor, Tensor]:
    """The clearance term of an IK that tracks tips ``x (B, 3)`` (m) with configurations
    ``q (B, n_q)``: the rows whose body (tube) comes within ``settings.barrier`` of the tissue of
    ``envs`` (one surface per row) are moved in the null space of the tip Jacobian, scaled by each
    variable's range (``robot.q_span``), by Gauss–Newton steps that bring the largest depth to
    ``−barrier`` (the tip stays to first order; the redundancy moves the body), each step's
    change at most ``step_lim (n_q,)`` (0: unlimited), then their tips are re-solved (``settings.ik_iterations``,
    ``tol`` m, no restarts). Up to ``settings.iterations`` rounds; where the redundancy cannot
    clear the body the configuration stays as close as the steps got. The term is monotone: a
    step after which the tip cannot be re-solved within ``10 tol`` (the tip comes first), or after
    which the body's largest depth is not smaller (it can move to another node), is not taken,
    and the row's next round tries a quarter of it; a variable on a bound that the step would push outwards is held
    (the null space of the remaining ones is used); a row whose last full step gained less than
    1 µm of depth is left as it is. With a ``bound``
    (a :class:`DepthBound` over the tracking's rows; ``rows (B,)``: which of them ``q`` holds,
    default all) the environment is queried only where the body may be within the barrier.
    ``fk``: the :class:`~tdcr_torch.robot.FKResult` of ``q`` when known (a tracking IK's solve
    has it), sparing the first round its FK. Returns the new ``q``; with ``fk`` and ``jacobian``
    (the tip Jacobian ``(B, 3, n_q)`` at ``q``, as a tracking IK's solve has it too), the new
    ``q``, its tips ``(B, 3)`` and its tip Jacobians, those of the rows moved from the re-solves
    (no FK of their own)."""
    from ..robot.ik import solve_ik
    from ..robot.sensitivity import tip_jacobian_sensitivity

    known = fk is not None and jacobian is not None  # the tips and Jacobians kept up to date and returned
    with torch.no_grad():  # the rows near the tissue, without a graph (most rows are clear)
        a, top, worst = _near_rows(robot, q, envs, settings, bound, rows, fk)
    if a.numel() == 0:  # most calls of a tracking IK: nothing near, nothing to set up
        return (q, fk.tip, jacobian) if known else q
    if known:
        tip, jac = fk.tip, jacobian
    span = robot.q_span
    step_lim = torch.where(step_lim > 0, step_lim, torch.full_like(step_lim, torch.inf))  # 0: no limit
    frac = torch.ones(q.shape[0], dtype=q.dtype, device=q.device)  # per row: the step's share (backtracking)
    eye = 1e-12 * torch.eye(3, dtype=q.dtype, device=q.device)
    radius = settings.tube_radius(robot)
    ids = torch.arange(q.shape[0]) if rows is None else rows.cpu()
    for _ in range(settings.iterations):
        go = frac[a] > 1e-3
        a, top, worst = a[go], top[go], worst[go]
        if a.numel() == 0:
            break
        # the largest depth's gradient: the query's at its node, pulled back through the FK
        fk_a, pullback = robot.fk_vjp(q[a])
        ar = torch.arange(len(a))
        at = fk_a.positions[ar, worst].detach().double().requires_grad_(True)  # (A, 3)
        with torch.enable_grad():
            top_a = torch.empty(len(a), dtype=torch.float64)
            for js in env_groups([envs[i] for i in a.tolist()]):
                jt = torch.tensor(js)
                top_a = top_a.index_put((jt,), envs[int(a[js[0]])].signed_depth(at[jt]).to(top_a))
            (n,) = torch.autograd.grad(top_a.sum(), at)
        top_a = (top_a.detach() + radius).to(q)
        gp = torch.zeros_like(fk_a.positions)
        gp[ar, worst] = n.to(gp)
        g = pullback(gp) * span  # (A, n_q), span-scaled
        J = jac[a] if known else tip_jacobian_sensitivity(robot, q[a])[1]
        Js = J * span  # (A, 3, n_q)
        lo, hi = q[a] <= robot.q_lower, q[a] >= robot.q_upper
        free = torch.ones_like(g, dtype=torch.bool)
        for _pass in range(2):  # a variable on a bound that the step would push outwards is held
            Jf, gf = Js * free[:, None], g * free
            d = gf - (Jf.mT @ torch.linalg.solve(Jf @ Jf.mT + eye, Jf @ gf[..., None]))[..., 0]  # null-space part
            free = free & ~((lo & (d > 0)) | (hi & (d < 0)))  # the step is -alpha d
        dd = (d * g).sum(-1).clamp_min(1e-18)
        alpha = (top_a.detach() + settings.barrier) / dd
        dq = -(alpha[:, None] * d) * span * frac[a, None]
        scale = (dq.abs() / step_lim).amax(-1).clamp_min(1.0)
        qa = robot.wrap_q(q[a] + dq / scale[:, None])
        qa = torch.maximum(torch.minimum(qa, robot.q_upper), robot.q_lower)
        res, J_a, fk_a = solve_ik(robot, x[a], qa, tol=tol, max_iter=settings.ik_iterations, restarts=0,
                                  return_jacobian=True, return_fk=True)
        keep = (res.error <= 10 * tol).nonzero()[:, 0]  # the tip comes first: a step that loses it is not taken
        # ... nor one that takes the body deeper (the largest depth can move to another node)
        new_top = torch.full((len(a),), -torch.inf, dtype=q.dtype, device=q.device)
        new_worst = worst.clone()
        if keep.numel():
            kl = keep.tolist()
            fk_k = fk_a if len(kl) == len(a) else fk_a.index(keep)
            with torch.no_grad():
                n_i, n_top, n_worst = _near_rows(robot, res.q[keep], [envs[int(a[i])] for i in kl], settings, bound,
                                                 ids[a[keep].cpu()], fk_k)
            new_top[keep[n_i]] = n_top
            new_worst[keep[n_i]] = n_worst
        taken = torch.zeros(len(a), dtype=torch.bool, device=q.device)
        taken[keep] = True
        taken &= new_top < top
        frac[a[~taken]] *= 0.25  # a shorter step is tried in the next round
        if bool(taken.any()):
            t = taken.nonzero()[:, 0]
            q = q.clone()
            q[a[t]] = res.q[t]
            if known:
                tip, jac = tip.clone(), jac.clone()
                tip[a[t]], jac[a[t]] = res.tip[t], J_a[t]
            full = frac[a[t]] == 1
            frac[a[t[full & (new_top[t] > top[t] - 1e-6)]]] = 0.0  # a full step that gained < 1 µm: done
        top = torch.where(taken, new_top, top)
        worst = torch.where(taken, new_worst, worst)
        near = top > -settings.barrier  # the rows still within the barrier
        a, top, worst = a[near], top[near], worst[near]
    return (q, tip, jac) if known else q


def clearest_start(robot, x: Tensor, q0: Tensor, err0: Tensor, envs: list, settings: ClearanceSettings, tol: float,
                   restarts: int, seed: int, k: int | None = None) -> Tensor:
    """Per row, the configuration reaching ``x (B, 3)`` (within ``10 tol``) whose body is clearest
    of the tissue among ``q0 (B, n_q)`` (reaching it with error ``err0 (B,)``; kept when already
    ``barrier`` clear) and ``restarts`` IK solutions from random configurations
    (:func:`~tdcr_torch.robot.ik.restart_configs` of the row's target and ``seed``): where a
    tracking motion starts (the only place it takes random restarts). With ``k``: the ``k``
    clearest, ``(B, k, n_q)``, clearest first (those that miss ``x`` last)."""
    from ..robot.ik import restart_configs, solve_ik

    B, n = q0.shape
    qr = restart_configs(robot, x, seed, restarts).reshape(B * restarts, n).to(q0.dtype)
    res = solve_ik(robot, x.repeat_interleave(restarts, 0), qr, tol=tol, restarts=0)
    cand = torch.cat((q0[:, None], res.q.reshape(B, restarts, n)), 1)  # (B, R + 1, n)
    err = torch.cat((err0[:, None], res.error.reshape(B, restarts)), 1)
    _, _, top = body_depths(robot, cand.reshape(-1, n), [e for e in envs for _ in range(restarts + 1)], settings)
    score = torch.where(err <= 10 * tol, top.reshape(B, restarts + 1), torch.full_like(err, float("inf")))
    score[:, 0] = torch.where(score[:, 0] <= -settings.barrier, torch.full_like(score[:, 0], -float("inf")),
                              score[:, 0])  # a clear given start is kept
    if k is None:
        return cand[torch.arange(B), score.argmin(1)]
    order = score.argsort(dim=1, stable=True)[:, :min(k, restarts + 1)]
    return cand[torch.arange(B)[:, None], order]
