import math
import pytest
import torch

from conftest import random_q
from tdcr_torch.robot import TendonRobot
from tdcr_torch.robot.ik import ik_unrolled, project_q, solve_ik, solve_ik_trajectory, tip_jacobian
from tdcr_torch.robot.sensitivity import _simpson_weights, tip_jacobian_sensitivity


@pytest.mark.parametrize("which, n", [("plane", 100), ("pleural", 200)])  # >= 99 %: a sample where one miss is not all
def test_round_trip_random_reachable(which, n, plane, pleural):
    rob = plane if which == "plane" else pleural
    q_true = random_q(rob, n, seed=11)
    targets = rob.fk(q_true).tip
    res = solve_ik(rob, targets)
    reached = (res.error <= 1e-4).float().mean().item()
    assert reached >= 0.99, reached
    assert torch.isfinite(res.q).all()
    # the reported tip is FK of the reported q
    assert (rob.fk(res.q).tip - res.tip).abs().max() < 1e-12
    # bounds are never violated
    assert (res.q >= rob.q_lower - 1e-12).all() and (res.q <= rob.q_upper + 1e-12).all()


def test_unreachable_target_gives_closest_not_nan(plane):
    targets = torch.tensor([[0.0, 0.0, 0.5], [0.3, 0.0, 0.0], [0.0, 0.0, 0.2]], dtype=torch.float64)
    res = solve_ik(plane, targets, restarts=1)
    assert torch.isfinite(res.q).all() and torch.isfinite(res.error).all()
    assert res.converged.tolist() == [False, False, True]
    assert res.error[0].item() == pytest.approx(0.3, abs=1e-6)  # straight robot is the closest it gets
    assert (res.q >= plane.q_lower).all() and (res.q <= plane.q_upper).all()


def test_restarts_do_not_depend_on_the_batch(plane):
    """A target's random restarts are a function of the target and the seed (issue 21): a row
    solved in two different batches gives the same result."""
    q_true = random_q(plane, 12, seed=7)
    targets = plane.fk(q_true).tip
    far = plane.q_upper.expand(12, -1).clone()  # a poor warm start: most rows need restarts
    a = solve_ik(plane, targets[:8], far[:8], max_iter=8, restarts=3)
    b = solve_ik(plane, torch.cat((targets[10:], targets[4:8], targets[:2])), far[:8], max_iter=8, restarts=3)
    assert int((a.iterations > 8).sum()) >= 4  # restarts were taken
    for ia, ib in ((4, 2), (5, 3), (6, 4), (7, 5), (0, 6), (1, 7)):
        # the same restarts: equal up to the batched kernels' rounding (another restart's solution
        # would differ by whole newtons), tips to 1e-12 m
        assert (a.q[ia] - b.q[ib]).abs().max() <= 1e-10 and (a.tip[ia] - b.tip[ib]).abs().max() <= 1e-12


def test_trajectory_warm_start(plane):
    q_path = torch.stack([torch.tensor([0.0, 0.0, 0.0, 4.0 * a, 2.0 * a], dtype=torch.float64)
                          for a in torch.linspace(0.2, 1.0, 6)])
    targets = plane.fk(q_path).tip
    res = solve_ik_trajectory(plane, targets[None].expand(2, -1, -1))
    assert res.q.shape == (2, 6, 5) and res.error.shape == (2, 6)
    assert res.converged.all()
    cold = solve_ik(plane, targets)
    assert res.iterations[0].sum() <= cold.iterations.sum()  # warm starts save work


def test_project_q_wraps_rotation(pleural):
    q = torch.tensor([[-1.0, 9.0, 1.0, 0.5, 3.5 * torch.pi]], dtype=torch.float64)
    p = project_q(pleural, q)
    assert p[0, :3].tolist() == [0.0, 3.5, 1.0] and p[0, 3].item() == 0.2
    assert p[0, 4].item() == pytest.approx(-0.5 * torch.pi)


def test_jacobian_matches_finite_differences(pleural):
    q = random_q(pleural, 3, seed=5)
    q[:, 3] = q[:, 3].clamp(0.06, 0.19)
    _, J = tip_jacobian(pleural, q)
    eps = 1e-6
    for k in range(pleural.n_q):
        dq = torch.zeros_like(q)
        dq[:, k] = eps
        fd = (pleural.fk(q + dq).tip - pleural.fk(q - dq).tip) / (2 * eps)
        assert (fd - J[:, :, k]).abs().max() < 1e-7


def test_unrolled_gradients_exact(plane):
    small = type(plane)(plane.spec.with_nodes(6))
    target = small.fk(torch.tensor([[3.0, 0.0, 1.0, 5.0, 0.0]], dtype=torch.float64)).tip.detach()
    q0 = torch.tensor([[2.0, 0.5, 0.5, 4.0, 0.5]], dtype=torch.float64)

    def f(t, q):
        return ik_unrolled(small, t, q, steps=3, backward_mode="unroll")

    assert torch.autograd.gradcheck(f, (target.clone().requires_grad_(), q0.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-5, rtol=1e-4)


def test_implicit_gradients_are_ift(plane):
    q_true = torch.tensor([[4.0, 0.0, 2.0, 6.0, 1.0]], dtype=torch.float64)
    target = plane.fk(q_true).tip.detach().requires_grad_()
    q = ik_unrolled(plane, target, backward_mode="implicit")
    assert (plane.fk(q.detach()).tip - target.detach()).norm() < 1e-5
    # d tip(q*(x)) / dx = I for a reached target on the free variables: exactly (1e-9) with the
    # forward-sensitivity Jacobian the sensitivity is built from, and within that Jacobian's
    # documented agreement with autograd's (~1e-6 relative) through the autograd FK
    from tdcr_torch.robot.ik import implicit_sensitivity
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    S = implicit_sensitivity(plane, q.detach())
    J = tip_jacobian_sensitivity(plane, q.detach())[1]
    assert torch.allclose(J @ S, torch.eye(3, dtype=torch.float64).expand(1, 3, 3), atol=1e-9)
    grads = torch.stack([torch.autograd.grad(plane.fk(q).tip[0, k], target, retain_graph=True)[0][0]
                         for k in range(3)])
    assert torch.allclose(grads, torch.eye(3, dtype=torch.float64), atol=1e-5)


def test_implicit_sensitivity_float32_and_metric(plane, pleural):
    from tdcr_torch.robot import TendonRobot
    from tdcr_torch.robot.ik import implicit_sensitivity

    for r64 in (plane, pleural):
        r32 = TendonRobot(r64.spec, dtype=torch.float32)
        g = torch.Generator().manual_seed(0)
        q = r64.q_lower + (r64.q_upper - r64.q_lower) * (0.1 + 0.8 * torch.rand(64, r64.n_q, generator=g,
                                                                                  dtype=torch.float64))
        S64 = implicit_sensitivity(r64, q)
        S32 = implicit_sensitivity(r32, q.float()).double()
        rel = (S32 - S64).norm(dim=-1) / S64.norm(dim=-1)
        assert float(rel.median()) < 1e-2, float(rel.median())  # float32 gradients are usable (measured 4e-5 / 6e-6)
    # minimum norm in the range metric: no other solution of J dq = dx has a smaller scaled norm
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    qm = (plane.q_lower + 0.5 * (plane.q_upper - plane.q_lower))[None]
    S = implicit_sensitivity(plane, qm)
    J = tip_jacobian_sensitivity(plane, qm)[1][0]
    span = plane.q_upper - plane.q_lower
    dx = torch.tensor([1e-3, -2e-3, 5e-4], dtype=torch.float64)
    dq = S[0] @ dx
    null = torch.linalg.svd(J * span)[2][3:]  # null space of J D (in scaled coordinates)
    z = dq / span
    assert float((null @ z).abs().max()) < 1e-10 * float(z.norm())  # z has no null-space component
    # a variable on a bound (a slack tendon) gets no sensitivity
    qs = qm.clone()
    qs[0, 1] = 0.0
    assert float(implicit_sensitivity(plane, qs)[0, 1].abs().max()) == 0.0


def test_bad_target_errors(plane):
    with pytest.raises(ValueError, match="target: expected shape"):
        solve_ik(plane, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="target: contains NaN"):
        solve_ik(plane, torch.tensor([0.0, float("nan"), 0.1], dtype=torch.float64))


def test_cold_start_table(pleural):
    from tdcr_torch.robot.ik import seed_table

    q, tip = seed_table(pleural)
    assert q.shape == (2048, pleural.n_q) and tip.shape == (2048, 3)
    assert (q >= pleural.q_lower).all() and (q <= pleural.q_upper).all()
    q2, _ = seed_table(pleural)
    assert q2 is q  # built once per robot
    assert torch.allclose(pleural.fk(q[:8]).tip, tip[:8], atol=1e-14)
    # a cold start from the nearest table entry needs fewer iterations than from home
    qs = random_q(pleural, 30, seed=21)
    tgt = pleural.fk(qs).tip
    cold = solve_ik(pleural, tgt, restarts=0)
    home = solve_ik(pleural, tgt, pleural.home(), restarts=0)
    assert cold.converged.float().mean() >= home.converged.float().mean()
    assert cold.iterations.float().mean() < home.iterations.float().mean()


@pytest.mark.parametrize("which, tol", [("plane", 5e-6), ("pleural", 5e-5)])
def test_sensitivity_jacobian_matches_autograd(which, tol, plane, pleural):
    """The forward-sensitivity Jacobian (derivative of the continuum map) equals the autograd
    derivative of the discrete FK to the discretization error: each column within ``tol``
    relative (measured over 64 random configurations: plane 2.6e-6, pleural 1.7e-5); the
    rotation column (e_z × tip) to 1e-12."""
    rob = plane if which == "plane" else pleural
    q = random_q(rob, 24, seed=21)
    t1, J1 = tip_jacobian(rob, q)
    t2, J2 = tip_jacobian_sensitivity(rob, q)
    assert (t1 - t2).abs().max() < 1e-15
    col = (J1 - J2).norm(dim=1) / J1.norm(dim=1)  # (B, n_q)
    assert col.max() < tol, col.max(0).values
    if rob.spec.rotation:
        assert col[:, -1].max() < 1e-12
    # a finer grid brings the two closer (the difference is discretization error)
    _, J1f = tip_jacobian(rob, q[:4], n_nodes=2 * rob.spec.backbone.n_nodes - 1)
    _, J2f = tip_jacobian_sensitivity(rob, q[:4], n_nodes=2 * rob.spec.backbone.n_nodes - 1)
    fine = ((J1f - J2f).norm(dim=1) / J1f.norm(dim=1)).max()
    assert fine < col[:4].max() / 4, (fine, col[:4].max())


def test_simpson_weights_integrate_cubics():
    for S in (2, 3, 4, 9, 10, 41):
        s = torch.linspace(0, 1, S, dtype=torch.float64)
        w = _simpson_weights(S, torch.float64, "cpu") / (S - 1)
        assert float(w.sum()) == pytest.approx(1.0, abs=1e-14)
        if (S - 1) % 2 == 0:
            assert float(w @ s**3) == pytest.approx(0.25, abs=1e-14)


def test_ik_autograd_jacobian_option_and_bad_option(plane):
    q_true = random_q(plane, 20, seed=4)
    targets = plane.fk(q_true).tip
    a = solve_ik(plane, targets, jacobian="autograd")
    b = solve_ik(plane, targets)
    assert a.converged.all() and b.converged.all()
    with pytest.raises(ValueError, match="jacobian"):
        solve_ik(plane, targets, jacobian="fd")


def test_q_difference_wraps_beta(pleural, plane):
    a = pleural.home((1,))
    b = a.clone()
    a[0, -1], b[0, -1] = 3.14, -3.13
    d = pleural.q_difference(a, b)
    assert abs(float(d[0, -1]) - (3.14 - (-3.13) - 2 * math.pi)) < 1e-12  # -0.0132 rad, not 6.27
    assert torch.equal(d[0, :-1], (a - b)[0, :-1])
    assert float(pleural.wrap_q(torch.tensor([[0, 0, 0, 0.1, 4.0]], dtype=torch.float64))[0, -1]) == 4.0 - 2 * math.pi
    x = torch.rand(3, 5, dtype=torch.float64)
    assert torch.equal(plane.q_difference(x, x * 0.5), x - x * 0.5)  # no rotation: plain difference


def test_host_lm_step_equals_the_tensor_step(plane, pleural):
    """The single-target LM step on host floats (ik._lm_step_host) is ik._lm_step: the same frozen
    set at the bounds, scaling, solve and projection (β wrapped), to rounding: 1e-15 times the
    condition number of the damped system (1e-9 damping on a rank-3 Jacobian makes it ~1e9)
    relative to the step."""
    from tdcr_torch.robot.ik import _lm_step, _lm_step_host

    for robot in (plane, pleural):
        g = torch.Generator().manual_seed(4)
        for k in range(20):
            q = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(1, robot.n_q, generator=g,
                                                                            dtype=torch.float64)
            if k % 3 == 0:  # some variables on their bounds
                q[0, 0], q[0, 1] = robot.q_lower[0], robot.q_upper[1]
            J = torch.randn(1, 3, robot.n_q, generator=g, dtype=torch.float64) * 0.01
            e = torch.randn(1, 3, generator=g, dtype=torch.float64) * 1e-3
            lam = [1e-9, 1e-2, 10.0][k % 3]
            want = _lm_step(robot, q, J, e, torch.tensor([lam], dtype=torch.float64))
            got = torch.tensor([_lm_step_host(robot, q[0].tolist(), J[0].tolist(), e[0].tolist(), lam)],
                               dtype=torch.float64)
            d = robot.q_difference(got, want).abs().max()
            JtJ = J[0].T @ J[0]
            cond = float(torch.linalg.cond(JtJ + lam * torch.diag(JtJ.diagonal().clamp_min(1e-12 * JtJ.diagonal().max()))))
            step = float(robot.q_difference(want, q).abs().max())
            assert d <= 1e-15 * cond * max(step, 1e-3), (k, float(d), cond, step)


def _near_targets(robot, n: int, seed: int, offset: float):
    """``n`` configurations inside the bounds (10–90 % of each range, drawn from ``seed``), their tips
    and targets ``offset`` m (per coordinate, normal) away from them."""
    g = torch.Generator().manual_seed(seed)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * (0.1 + 0.8 * torch.rand(n, robot.n_q, generator=g,
                                                                                  dtype=torch.float64))
    with torch.no_grad():
        tips = robot.fk(q).tip
    return q, tips, tips + offset * torch.randn(n, 3, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("which", ["plane", "pleural"])
def test_single_target_solve_equals_the_batched_loop(which, plane, pleural):
    """One target on the one-call backend runs ik._lm_one (scalar control flow, FK and Jacobian
    from one native call); it takes the batched loop's iterations and reaches its solution (to
    1e-9 in q), warm and cold, and a bad warm start stays unconverged the same way."""
    robot = {"plane": plane, "pleural": pleural}[which]
    q, _, targets = _near_targets(robot, 6, 2, 2e-3)
    for i in range(6):
        q0 = q[(i + 1) % 6] if i % 2 else q[i]  # far and near warm starts
        a = solve_ik(robot, targets[i], q0, restarts=0)
        robot.backend.fused = False  # the batched loop on the per-stage FK and the torch Jacobian
        try:
            b = solve_ik(robot, targets[i], q0, restarts=0)
        finally:
            del robot.backend.fused
        assert int(a.iterations) == int(b.iterations) and bool(a.converged) == bool(b.converged)
        assert robot.q_difference(a.q, b.q).abs().max() < 1e-9
        assert abs(float(a.error) - float(b.error)) < 1e-12


_FK_FIELDS = ("tip", "positions", "rotations", "s", "sigma", "v", "u", "tendon_lengths", "backbone_length", "residual",
              "converged")


def _bound_cases(robot, n: int, seed: int, at_start: slice | None = None):
    """``n`` random starts ``q0`` (every fourth with a slack first tendon, the next ones with the
    second at its largest tension) and targets ``x`` from them: half near (5 % of each range),
    half far, the rows ``at_start`` at their starts' own tips."""
    g = torch.Generator().manual_seed(seed)
    q0 = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(n, robot.n_q, generator=g, dtype=torch.float64)
    q0[::4, 0] = robot.q_lower[0]  # slack tendons
    q0[1::4, 1] = robot.q_upper[1]
    dq = (torch.rand(n, robot.n_q, generator=g, dtype=torch.float64) - 0.5) * robot.q_span
    dq[::2] *= 0.05
    if at_start is not None:
        dq[at_start] = 0.0
    with torch.no_grad():
        x = robot.fk(torch.maximum(torch.minimum(q0 + dq, robot.q_upper), robot.q_lower)).tip
    return q0, x


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural", "rao2021_two_segment"])
def test_native_single_target_solve_is_the_host_loop_to_the_last_bit(name):
    """One float64 target's solve runs in one native call (``csrc/lm.c``, through
    ``Backend.lm_one``): the host loop of ik._lm_one and its step ik._lm_step_host in C. Warm
    (with the start's tip and Jacobian) and cold, near and far, with variables on their bounds
    and β wrapped: the same q, tip, Jacobian, error, trials and FK at the solution as the host
    loop, bit for bit; an exactly singular step (a zero Jacobian whose damping floor underflows)
    declines to the host loop, whose tensor step reports it."""
    from tdcr_torch.robot.ik import _lm_one
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    robot = TendonRobot(name)
    n = 24
    q0, x = _bound_cases(robot, n, 7)
    fields = _FK_FIELDS
    native_fk = 0
    for i in range(n):
        starts = [None, tip_jacobian_sensitivity(robot, q0[i:i + 1])]
        for start in starts:
            a = _lm_one(robot, x[i:i + 1], q0[i:i + 1], 1e-5, 20, 1e-2, None, start)
            robot._lm_one_native = lambda *args, **kw: None  # the host loop
            try:
                b = _lm_one(robot, x[i:i + 1], q0[i:i + 1], 1e-5, 20, 1e-2, None, start)
            finally:
                del robot._lm_one_native
            for u, v in zip(a[:6], b[:6]):
                assert torch.equal(u, v), (i, u, v)
            assert (a[6] is None) == (b[6] is None)
            if a[6] is not None:
                native_fk += 1
                assert all(torch.equal(getattr(a[6], f), getattr(b[6], f)) for f in fields)
                assert a[6].iterations == b[6].iterations
    assert native_fk >= n  # the cold solves' FK at least
    # the native call itself (not the host loop) answered: a solve on a robot without it differs in time only
    assert robot._lm_one_native(x[:1], q0[:1], None, 1e-5, 20, 1e-2, None) is not None
    # a zero Jacobian and a damping whose floor underflows: the system is exactly zero, declined
    zero = (x[:1], torch.zeros(1, 3, robot.n_q, dtype=torch.float64))
    assert robot._lm_one_native(x[:1] + 0.01, q0[:1], zero, 1e-5, 20, 1e-2, None) is not None
    assert robot._lm_one_native(x[:1] + 0.01, q0[:1], zero, 1e-5, 20, 1e-300, None) is None


def _lockstep_host(robot, x, q, start, tol, max_iter, lam0, keep):
    """The reference of the native batched solve: ik._lm's lockstep loop with each row's step
    ik._lm_step_host and its error on host floats, each iteration's trials (the active rows in
    batch order) one fk_and_tip_jacobian call."""
    import math

    from tdcr_torch.robot.ik import _lm_step_host

    B = x.shape[0]
    q = [list(r) for r in q.tolist()]
    if start is None:
        fk, J = robot.fk_and_tip_jacobian(torch.tensor(q, dtype=torch.float64))
        tip, J = fk.tip.tolist(), [r for r in J.unbind(0)]
        fks = [fk.index(torch.tensor([b])) for b in range(B)] if keep else None
    else:
        tip, J, fks = start[0].tolist(), [r for r in start[1].unbind(0)], [None] * B
    xl = x.tolist()

    def error(b, t):
        e = [xl[b][0] - t[0], xl[b][1] - t[1], xl[b][2] - t[2]]
        return math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), e

    err = [error(b, tip[b])[0] for b in range(B)]
    lam, iters = [float(lam0)] * B, [0] * B
    active = [e > tol for e in err]
    for _ in range(max_iter):
        idx = [b for b in range(B) if active[b]]
        if not idx:
            break
        steps = [_lm_step_host(robot, q[b], J[b].tolist(), error(b, tip[b])[1], lam[b]) for b in idx]
        res, Jt = robot.fk_and_tip_jacobian(torch.tensor(steps, dtype=torch.float64))
        tt = res.tip.tolist()
        for k, b in enumerate(idx):
            e_try = error(b, tt[k])[0]
            iters[b] += 1
            if e_try < err[b]:
                q[b], tip[b], err[b], J[b] = steps[k], tt[k], e_try, Jt[k]
                if keep:
                    fks[b] = res.index(torch.tensor([k]))
                lam[b] = max(lam[b] / 3, 1e-9)
            else:
                lam[b] = lam[b] * 4
            active[b] = err[b] > tol and lam[b] < 1e8
    rest = [b for b in range(B) if keep and fks[b] is None]
    if rest:
        with torch.no_grad():
            res = robot.fk(torch.tensor([q[b] for b in rest], dtype=torch.float64), check_bounds=False)
        for k, b in enumerate(rest):
            fks[b] = res.index(torch.tensor([k]))
    return (torch.tensor(q, dtype=torch.float64), torch.tensor(tip, dtype=torch.float64),
            torch.tensor(err, dtype=torch.float64), torch.tensor(iters), torch.stack(J), fks)


@pytest.mark.parametrize("name", ["paper_plane", "paper_pleural", "rao2021_two_segment"])
def test_native_batched_solve_is_the_lockstep_host_loop_to_the_last_bit(name):
    """A float64 batch's solve runs in one native call (``csrc/lm.c``, ``Backend.lm_batch``):
    ik._lm's lockstep loop, each row's step ik._lm_step_host, each iteration's trials one forward
    call. Against that loop written out on host floats over the same forward calls: the same q,
    tip, Jacobian (the one at every returned q), error, trials per row and FK at the solutions,
    bit for bit, cold and warm (rows already within tolerance at their start among them), with
    variables on their bounds and β wrapped. Within 1e-9 in q of the torch loop, with its
    iterations; an exactly singular step declines to that loop."""
    from tdcr_torch.robot.ik import _lm
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    robot = TendonRobot(name)
    n = 40
    q0, x = _bound_cases(robot, n, 11, at_start=slice(3, None, 8))  # those rows inactive from the first iteration
    fields = _FK_FIELDS
    start = tip_jacobian_sensitivity(robot, q0)
    for st in (None, start):
        for keep in (False, True):
            a = robot._lm_batch_native(x, q0, st, 1e-5, 20, 1e-2, None, keep)
            b = _lockstep_host(robot, x, q0, st, 1e-5, 20, 1e-2, keep)
            for name_, u, v in zip(("q", "tip", "err", "iters", "J"), a[:5], b[:5]):
                assert torch.equal(u, v), (name_, st is None, keep, (u - v).abs().max())
            assert bool(a[5].all())  # the Jacobian is the one at every returned q
            assert (a[6] is not None) == keep
            if keep:
                for f in fields:
                    want = torch.cat([getattr(r, f) for r in b[5]])
                    assert torch.equal(getattr(a[6], f), want), f
    assert int(a[3].max()) > 2 and int((a[3] == 0).sum()) >= n // 8  # far rows iterate, the rows at their targets do not
    # _lm takes it; the torch loop agrees to rounding
    out = _lm(robot, x, q0.clone(), 1e-5, 20, 1e-2, None, "sensitivity", None, True, True)
    assert torch.equal(out[0], robot._lm_batch_native(x, q0, None, 1e-5, 20, 1e-2, None, True)[0])
    robot._lm_batch_native = lambda *args, **kw: None
    try:
        ref = _lm(robot, x, q0.clone(), 1e-5, 20, 1e-2, None, "sensitivity", None, True, True)
    finally:
        del robot._lm_batch_native
    assert torch.equal(out[3], ref[3])
    assert robot.q_difference(out[0], ref[0]).abs().max() < 1e-9
    # an exactly zero system in one row: declined, nothing returned
    zero = (x, torch.zeros(n, 3, robot.n_q, dtype=torch.float64))
    assert robot._lm_batch_native(x + 0.01, q0, zero, 1e-5, 20, 1e-300, None, False) is None


@pytest.mark.parametrize("which", ["plane", "pleural"])
def test_return_fk_is_the_fk_at_the_solution(which, plane, pleural):
    """solve_ik(return_fk=True) returns the FK at the solutions: the one the single-target solve
    evaluated (warm or cold, with or without the start's tip and Jacobian) or, batched, the
    accepted trials' (and one FK for the rows no trial moved from a given start); its backbone
    is robot.fk's of the returned q exactly (the same native forward)."""
    robot = {"plane": plane, "pleural": pleural}[which]
    q, tips, x = _near_targets(robot, 4, 5, 1e-3)
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity
    t0, J0 = tip_jacobian_sensitivity(robot, q[:1])
    ta, Ja = tip_jacobian_sensitivity(robot, q)
    xm = torch.where(torch.arange(4)[:, None] % 2 == 0, x, tips)  # batched: some rows already at their target
    cases = [(x[:1], q[:1], None), (x[:1], q[:1], (t0, J0)), (tips[:1], q[:1], (t0, J0)), (x, q, None), (x[0], q[0], None),
             (x, q, (ta, Ja)), (xm, q, (ta, Ja)), (xm, q, None)]
    for target, q0, start in cases:
        res, J, fk = solve_ik(robot, target, q0, restarts=0, return_jacobian=True, q0_tip_jacobian=start, return_fk=True)
        with torch.no_grad():
            ref = robot.fk(res.q, check_bounds=False)
        assert fk.positions.shape == ref.positions.shape == (*target.shape[:-1], robot.spec.backbone.n_nodes, 3)
        assert torch.equal(fk.positions, ref.positions) and torch.equal(fk.s, ref.s)
        assert torch.equal(fk.tip, res.tip)
        res2, fk2 = solve_ik(robot, target, q0, restarts=0, q0_tip_jacobian=start, return_fk=True)
        assert torch.equal(res2.q, res.q) and torch.equal(fk2.positions, fk.positions)


@pytest.mark.parametrize("which", ["plane", "pleural"])
def test_warm_step_is_solve_ik_to_the_last_bit(which, plane, pleural):
    """ik.warm_step (the tracking loop's step, without the per-call checks) returns exactly what
    solve_ik(restarts=0, return_jacobian=True, q0_tip_jacobian=..., return_fk=...) does: one
    target (the host-float loop) and a batch, with some rows already at their targets, with and
    without the FK; the arguments are left as they were."""
    from tdcr_torch.robot.ik import warm_step
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    robot = {"plane": plane, "pleural": pleural}[which]
    q, tips, x = _near_targets(robot, 4, 7, 1e-3)
    xm = torch.where(torch.arange(4)[:, None] % 2 == 0, x, tips)
    for target, q0 in ((x[:1], q[:1]), (xm, q)):
        t0, J0 = tip_jacobian_sensitivity(robot, q0)
        keep = (q0.clone(), t0.clone(), J0.clone())
        for want_fk in (False, True):
            ref = solve_ik(robot, target, q0, restarts=0, return_jacobian=True, q0_tip_jacobian=(t0, J0),
                           return_fk=want_fk)
            qs, tip, err, J, fk = warm_step(robot, target, q0, (t0, J0), 1e-5, 100, want_fk)
            assert torch.equal(qs, ref[0].q) and torch.equal(tip, ref[0].tip) and torch.equal(err, ref[0].error)
            assert torch.equal(J, ref[1])
            assert (fk is None) == (not want_fk)
            if want_fk:
                assert torch.equal(fk.positions, ref[2].positions) and torch.equal(fk.s, ref[2].s)
            assert torch.equal(q0, keep[0]) and torch.equal(t0, keep[1]) and torch.equal(J0, keep[2])
