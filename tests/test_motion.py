"""The continuous motion (planning/motion.py): the path, tracking, the clearance term using the
redundancy, the planner's trajectory and `tdcr plan`'s exit 3."""

import json
import math

import pytest
import torch

from tdcr_torch.cli import main
from tdcr_torch.planning.motion import ClearanceSettings, execute_motion, motion_path
from tdcr_torch.robot import TendonRobot
from tdcr_torch.tasks.clearance import body_penetration
from tdcr_torch.tasks.geometry import Plane

from conftest import ROOT

D = dict(dtype=torch.float64)


def test_path_steps_and_waypoints():
    W = torch.tensor([[[0, 0, 0], [0.0105, 0, 0], [0.0105, 0.002, 0]],
                      [[0, 0, 0], [0.002, 0, 0], [0.002, 0.0031, 0]]], **D)
    path, steps = motion_path(W, 1e-3)
    # per row: 10.5 mm -> 11 steps, 2 mm -> 2; 2 mm -> 2, 3.1 mm -> 4; the shorter path holds its end
    assert steps.tolist() == [[0, 11, 13], [0, 2, 6]] and path.shape == (2, 14, 3)
    assert torch.equal(path[0, steps[0]], W[0]) and torch.equal(path[1, steps[1]], W[1])
    assert float(torch.linalg.vector_norm(path[:, 1:] - path[:, :-1], dim=-1).max()) <= 1e-3 + 1e-15
    assert bool((path[1, 6:] == W[1, -1]).all())
    one, s1 = motion_path(W[1:], 1e-3)  # a row's path is its own, whatever shares the batch
    assert s1.tolist() == [[0, 2, 6]] and torch.equal(one[0], path[1, :7])
    p1, s1 = motion_path(W[:, :1], 1e-3)  # one waypoint: the motion is that point
    assert s1.tolist() == [[0], [0]] and torch.equal(p1, W[:, :1])
    with pytest.raises(ValueError, match="step"):
        motion_path(W, 0.0)


def _wall():
    """paper_plane at q_a = [6, 0, 0, 3, 0] N has its middle 3 mm deep behind this plane; a
    configuration with the same tip (a null-space walk from q_a) keeps the body 1 mm clear."""
    o = torch.tensor([0.002244703695799796, 0.013112490893088302, 0.09743721305338385], **D)
    w = torch.tensor([0.029104139943340896, -0.9995763847941579, 0.0], **D)
    h = torch.tensor([0.03295208889174306, 0.0009594486435653379, 0.9994564719366076], **D)
    n = torch.linalg.cross(w, h)
    return Plane(o - 0.002 * n / n.norm(), w, h)


def test_motion_uses_the_redundancy_to_keep_clear():
    robot = TendonRobot("paper_plane")
    qa = torch.tensor([[6.0, 0.0, 0.0, 3.0, 0.0]], **D)
    env = _wall()
    assert float(body_penetration(robot, qa, env).centerline) > 2e-3  # the start is in the tissue
    tip = robot.fk(qa).tip[0]
    W = torch.stack((tip, tip + torch.tensor([0.0, 0.0, -0.002], **D), tip + torch.tensor([0.0, 0.002, -0.002], **D)))
    # a path in free space beside the wall (not a trace on it): the straight polyline
    plain = execute_motion(robot, W[None], qa, environment=env, clearance=None, follow_surface=False)
    assert float(plain.penetration.max()) > 2e-3 and float(plain.error.max()) <= 1e-5
    m = execute_motion(robot, W[None], qa, environment=env, clearance=ClearanceSettings(), follow_surface=False)
    assert float(m.penetration.max()) <= 5e-4, m.penetration
    assert float(m.error.max()) <= 1e-5
    assert float(m.max_tip_step) <= 1e-3 + 2e-5
    assert torch.allclose(m.tip[0, m.waypoint_steps[0]], W, atol=1e-5)
    assert bool((m.t[0, 1:] >= m.t[0, :-1]).all()) and float(m.t[0, -1]) > 0


def test_the_motion_traces_the_surface_between_waypoints():
    """With an environment the path lies on the surface: chords between waypoints on a sphere
    become arcs over it (off the surface by 0, not by the chord's sagitta), each waypoint is
    touched at its foot point; a path on a plane through points on it is unchanged."""
    from tdcr_torch.planning.motion import motion_path, surface_path
    from tdcr_torch.tasks.geometry import Plane, Sphere

    sph = Sphere(torch.tensor([0.12, 0.0, 0.12], **D), 0.02)
    ang = torch.linspace(-1.2, 1.2, 5, **D)
    W = sph.center + 0.02 * torch.stack((-torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)), -1)  # on it
    W[2] = sph.center + 0.025 * (W[2] - sph.center) / 0.02  # a waypoint 5 mm off it
    path, idx = motion_path(W[None], 1e-3)
    assert float(sph.distance(path[0]).max()) > 1.5e-3  # the chords cut in
    on = surface_path(path, idx, [sph], 1e-3)
    assert float(sph.distance(on[0]).max()) < 1e-12
    assert torch.allclose(on[0, idx[0, 2]], sph.project(W[2:3])[0], atol=1e-12)
    plane = Plane([0.1, 0.0, 0.1], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    Wp = plane.from_plane(torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.02], [0.03, 0.0, 0.0]], **D))
    pp, ip = motion_path(Wp[None], 1e-3)
    assert torch.allclose(surface_path(pp, ip, [plane], 1e-3), pp, atol=1e-12)


def test_plan_has_the_motion_and_exit_3(tmp_path, capsys):
    ck = ROOT / "checkpoints" / "eight_mlp.ckpt"
    if not ck.exists():
        pytest.skip("no shipped checkpoint")
    out = tmp_path / "plan.json"
    assert main(["plan", "--ckpt", str(ck), "--context", "0.094,0.0,0.125,0.02,0.02,1", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    tr = d["trajectory"]
    assert len(tr["t"]) == len(tr["q"]) == len(tr["tip"]) > len(d["waypoints"])
    assert tr["max_tip_step"] <= 1e-3 + 2e-5 and d["motion_failures"] == []
    # an unreachable context: the motion cannot be executed within tolerance -> one line, exit 3
    capsys.readouterr()
    code = main(["plan", "--ckpt", str(ck), "--context", "0.3,0.0,0.125,0.02,0.02,1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3 and len([e for e in err if e.startswith("tdcr:") and "warning" not in e]) == 1


def test_motion_readings_equal_the_full_query():
    """The motion's penetration readings query the environment only where the 1-Lipschitz bound
    leaves a node possibly in the tissue (planning/motion._readings); they equal the full
    step-by-step query (tasks/clearance.body_depths) exactly, centerline and tube, on a motion
    that enters and leaves a sphere and beside a wall, two rows with their own environments."""
    from tdcr_torch.planning.motion import _readings
    from tdcr_torch.tasks.clearance import body_depths
    from tdcr_torch.tasks.geometry import Sphere

    robot = TendonRobot("paper_plane")
    t = torch.linspace(0, 1, 53, **D)[:, None]
    qa = torch.tensor([6.0, 0.0, 0.0, 3.0, 0.0], **D)
    qb = torch.tensor([0.0, 4.0, 2.0, 0.0, 0.0], **D)
    Qs = torch.stack((qa + t * (qb - qa), qb + t * (qa - qb) * 0.5))  # (2, 53, 5)
    mid = robot.fk(Qs[0, 26]).positions[6]
    envs = [Sphere(mid + torch.tensor([0.0, 0.001, 0.0], **D), 0.002), _wall()]
    for radius in (None, 1e-3):
        settings = ClearanceSettings(radius=radius)
        cen, tube = _readings(robot, Qs, envs, settings)
        ref_c, ref_t, _ = body_depths(robot, Qs.reshape(-1, 5), [e for e in envs for _ in range(53)], settings)
        # to the FK's rounding: one batch of 106 here, 53 per environment there (1e-17 m)
        assert torch.allclose(cen, ref_c.reshape(2, 53), rtol=0, atol=1e-15), radius
        assert torch.allclose(tube, ref_t.reshape(2, 53), rtol=0, atol=1e-15), radius
        assert float(cen[0].max()) > 5e-4 and float((cen[0] == 0).double().mean()) > 0.05  # enters and leaves
        assert float(cen[1].max()) > 1e-3


def test_a_jumping_segment_is_bridged_over_the_surface():
    """Across the crease of two overlapping spheres the foot points jump from one to the other;
    the segment is bridged there and projected again (8 rounds), so it runs down into the crease
    (within 0.25 mm of the union; 0.17 mm measured) instead of keeping the straight line between
    its ends' feet (2.2 mm off); the waypoints' feet stay, the steps stay even."""
    from tdcr_torch.planning.motion import motion_path, surface_path
    from tdcr_torch.tasks.geometry import Sphere, SphereUnion

    a, b = torch.tensor([0.1, 0.0, 0.1], **D), torch.tensor([0.1, 0.03, 0.1], **D)
    env = SphereUnion([Sphere(a, 0.02), Sphere(b, 0.02)])
    W = torch.stack((a + torch.tensor([-0.021, -0.005, 0.0], **D), b + torch.tensor([-0.021, 0.005, 0.0], **D)))
    path, idx = motion_path(W[None], 1e-3)
    on = surface_path(path, idx, [env], 1e-3)[0]
    feet = env.closest_point(W)[0]
    assert torch.allclose(on[idx], feet, atol=1e-12)
    chord = feet[0] + torch.linspace(0, 1, len(on), **D)[:, None] * (feet[1] - feet[0])
    assert float(env.distance(chord).max()) > 2e-3  # what the straight line would leave
    assert float(env.distance(on).max()) < 2.5e-4, float(env.distance(on).max())
    steps = torch.linalg.vector_norm(on[1:] - on[:-1], dim=-1)
    assert float(steps.max() - steps.min()) < 0.15 * float(steps.mean())


def test_a_fresh_plans_motion_steps_stay_within_the_limits():
    """Two plans of a fresh pleural protocol (seed 2, `tdcr fit --config pleural/mlp`; inputs
    rounded to the micrometre): on the first the path laid on the cavity had steps of up to
    1.93 mm (1.14 mm from the rounded inputs: its feet jumped by less than the bridging
    threshold, and one refinement kept them); on the second the tracking lags the path by up to
    4 mm and caught up in a 2.5 mm tip step. Now the path is made finer until no step on
    the surface exceeds 1 mm, and no tip step exceeds 1.5 mm (the default ``max_tip_step``): the
    lagging plan's error shows instead."""
    from tdcr_torch.tasks import load_task

    task = load_task("pleural")
    robot = TendonRobot(task.robot)
    ctx = torch.tensor([[0.083241, 0.006757, 0.0643, 1.210415, 1.0], [0.043735, -0.007046, 0.03307, 0.68201, 1.0]], **D)
    W = torch.tensor([
        [[0.083104, 0.006968, 0.06453], [0.08675, 0.019941, 0.085302], [0.08656, 0.003134, 0.097429],
         [0.086256, -0.004427, 0.078551], [0.084375, 0.003357, 0.069552], [0.088137, -0.002357, 0.089379],
         [0.08842, 0.009739, 0.098028], [0.085794, 0.018603, 0.081192], [0.084113, 0.006102, 0.065889]],
        [[0.044749, -0.003716, 0.035779], [0.046991, 0.002393, 0.043388], [0.047883, -0.001971, 0.055141],
         [0.043549, -0.011384, 0.052841], [0.043324, -0.008205, 0.036205], [0.041678, -0.012282, 0.04789],
         [0.046118, -0.004693, 0.053335], [0.04728, 0.001298, 0.043539], [0.045393, -0.004417, 0.033398]]], **D)
    q0 = torch.tensor([[0.582527, 0.97877, 0.00237, 0.11675, -1.085476],
                       [0.117242, 1.239022, 0.916183, 0.068425, 1.465732]], **D)
    envs = [task.environment(k) for k in ctx]
    m = execute_motion(robot, W, q0, environment=envs, tol=1e-5, start_restarts=0)  # the given start only
    target_steps = torch.linalg.vector_norm(m.target[:, 1:] - m.target[:, :-1], dim=-1)
    assert float(target_steps.max()) <= 1e-3 + 1e-12, target_steps.amax(-1)
    assert float(m.max_tip_step.max()) <= 1.5e-3 + 1e-12, m.max_tip_step
    assert float(m.error[0].max()) <= 1e-4 and float(m.error[1].max()) > 1e-3  # the second lags (reported)
    # with the candidate starts (the default): the lagging motion is tracked again from the four
    # clearest of 16 random-start solutions at its first waypoint, and one follows the whole path
    # with the body out of the tissue (the given start's branch ran into a slack tendon and kept
    # 6 mm of the body outside the cavity)
    m = execute_motion(robot, W, q0, environment=envs, tol=1e-5)
    assert float(m.error.max()) <= 10 * 1e-5 and float(m.penetration.max()) <= 5e-4, (m.error.amax(-1), m.penetration)
    assert float(m.max_tip_step.max()) <= 1.5e-3 + 1e-12
    with pytest.raises(ValueError, match="max_tip_step"):
        execute_motion(robot, W[:1], q0[:1], max_tip_step=0.0)
    with pytest.raises(ValueError, match="start_tracks"):
        execute_motion(robot, W[:1], q0[:1], start_tracks=-1)


def test_candidates_in_rounds_choose_as_all_tracked_at_once():
    """The candidate motions of a lagging plan (the second of the fresh pleural plans above) are
    tracked in rounds, the random starts only where neither the given motion (its start moved
    clear, with the clearance term) nor the given start without the term follows the path clear
    of the tissue, and a lagging candidate is given up while another follows: the motion kept is
    the one the rule picks among all of them tracked to the end in one batch (in the rule's
    order: the given motion, the given start without the term, the four clearest starts), and
    fewer steps are solved."""
    from tdcr_torch.planning import motion as mo
    from tdcr_torch.tasks import load_task
    from tdcr_torch.tasks.clearance import ClearanceSettings, clearest_start, keep_clear
    from tdcr_torch.robot.ik import solve_ik

    task = load_task("pleural")
    robot = TendonRobot(task.robot)
    ctx = torch.tensor([[0.043735, -0.007046, 0.03307, 0.68201, 1.0]], **D)
    W = torch.tensor([[[0.044749, -0.003716, 0.035779], [0.046991, 0.002393, 0.043388], [0.047883, -0.001971, 0.055141],
                       [0.043549, -0.011384, 0.052841], [0.043324, -0.008205, 0.036205], [0.041678, -0.012282, 0.04789],
                       [0.046118, -0.004693, 0.053335], [0.04728, 0.001298, 0.043539], [0.045393, -0.004417, 0.033398]]],
                     **D)
    q0 = torch.tensor([[0.117242, 1.239022, 0.916183, 0.068425, 1.465732]], **D)
    env = task.environment(ctx[0])
    solved = {"rows": 0}
    real = mo.solve_ik

    def counted(robot_, x, q, **kw):
        solved["rows"] += x.shape[0]
        return real(robot_, x, q, **kw)

    mo.solve_ik = counted
    try:
        m = execute_motion(robot, W, q0, environment=env, tol=1e-5)
    finally:
        mo.solve_ik = real
    # the reference: every candidate tracked to the end, one batch, no giving up
    settings, tol = ClearanceSettings(), 1e-5
    path = m.target
    lim = 0.05 * robot.q_span
    first = solve_ik(robot, path[:, 0], robot.wrap_q(q0), tol=tol, max_iter=20, restarts=0)
    Qs, _, _ = mo._track(robot, path, first.q, None, settings, tol, 20, lim, None, 1.5e-3)
    starts = torch.cat([first.q, clearest_start(robot, path[:, 0], first.q, first.error, [env], settings, tol, 16, 0,
                                                k=4)[0]])
    starts = keep_clear(robot, starts, path[:, 0].expand(5, 3), [env] * 5, settings, tol, lim)
    Qc, _, gone = mo._track(robot, path.expand(5, -1, -1), starts, [env] * 5, settings, tol, 20, lim,
                            torch.ones(5, dtype=torch.bool), 1.5e-3)
    assert not bool(gone.any())
    allQ = torch.cat((Qc[:1], Qs, Qc[1:]))
    err = torch.linalg.vector_norm(robot.fk(allQ).tip - path, dim=-1).amax(-1)
    pen, tube = mo._readings(robot, allQ, [env] * 6, settings)
    score = torch.where(err <= 10 * tol, pen.amax(-1), err + 1.0)
    assert float(err[0]) > 1e-3 or float(tube[0].max()) > 0  # the given motion lags or touches: candidates
    assert float(err[1]) > 1e-3 and float(score[2:].min()) < float(score[:2].min())  # a random start wins
    best = int(score.argmin())
    assert torch.allclose(m.q[0], allQ[best], atol=1e-12, rtol=0), (best, score)
    T = path.shape[1]
    assert solved["rows"] < 1 + 6 * (T - 1), solved  # the six motions' steps, tracked at once (and before)


def test_the_last_round_tracks_the_other_random_starts():
    """A double-sphere plan (the shipped network's waypoints for a sampled context, rounded to the
    micrometre) whose given start and its four clearest starts (the given one among them) all keep
    the node 1 cm before the tip 2.2 mm inside a sphere (the three random ranks tracked at once): the last round tracks the
    other random starts that reach the first waypoint (each given up as soon as it lags), and one
    follows the path with the body out."""
    from tdcr_torch.planning import motion as mo
    from tdcr_torch.tasks import load_task

    task = load_task("double_sphere")
    robot = TendonRobot(task.robot)
    ctx = torch.tensor([0.112268, -0.029654, 0.097552, 0.019218, 0.024167, 1.0], **D)
    W = torch.tensor([[[0.111252, -0.030704, 0.099806], [0.121488, -0.021991, 0.101877], [0.110799, -0.022539, 0.10683],
                       [0.103045, -0.021969, 0.121595], [0.103965, -0.015359, 0.131289]]], **D)
    q0 = torch.tensor([[10.604448, 18.139582, 0.0, 0.0, 7.536108]], **D)
    env = task.environment(ctx)
    m = execute_motion(robot, W, q0, environment=env, tol=1e-5, start_restarts=0, standoffs=())  # the given start only
    assert float(m.penetration.max()) > 2e-3 and float(m.error.max()) <= 1e-4
    calls = []
    real = mo._track

    def counted(*a, **k):
        out = real(*a, **k)
        calls.append(int(a[2].shape[0]))  # rows tracked
        return out

    mo._track = counted
    try:
        m = execute_motion(robot, W, q0, environment=env, tol=1e-5)
    finally:
        mo._track = real
    # the given motion, the same start without the term, the four clearest starts in one track
    # (none clears the body; one of them is the given start, whose motion is the given one, not
    # tracked again: three rows), then the last round, the other starts that reach the waypoint
    from tdcr_torch.tasks.clearance import ClearanceSettings as CS, clearest_start

    first = mo.solve_ik(robot, m.target[:, 0], robot.wrap_q(q0), tol=1e-5, max_iter=20, restarts=0)
    ranks = clearest_start(robot, m.target[:, 0], first.q, first.error, [env], CS(), 1e-5, 16, 0, k=4)[0]
    assert int((ranks == first.q).all(-1).sum()) == 1
    assert len(calls) == 4 and calls[:3] == [1, 1, 3] and calls[3] >= 1, calls
    assert float(m.penetration.max()) <= 5e-4 and float(m.error.max()) <= 1e-4, (m.penetration.max(), m.error.max())


def test_a_given_motion_that_lags_is_tracked_to_the_end_where_nothing_else_follows():
    """The given motion (its start moved clear, the clearance term on) is given up as soon as it
    lags the path; where the same start without the term lags too (here the path runs out of the
    workspace, 5 cm past its reach), it is tracked to the end after all, and the motion kept is
    the one of the two that lags least (the given one first of equals): each equal, step by step,
    to that start tracked alone to the end."""
    from tdcr_torch.planning import motion as mo
    from tdcr_torch.tasks.clearance import keep_clear

    robot = TendonRobot("paper_plane")
    qa = torch.tensor([[6.0, 0.0, 0.0, 3.0, 0.0]], **D)
    env = _wall()
    tip = robot.fk(qa).tip[0]
    out = tip + 0.05 * tip / tip.norm()
    W = torch.stack((tip, tip + torch.tensor([0.0, 0.0, -0.002], **D), out))[None]
    calls = []
    real = mo._track

    def counted(*a, **k):
        res = real(*a, **k)
        calls.append((int(a[2].shape[0]), a[3] is not None and bool(a[8].any()), int(res[2].sum())))
        return res

    mo._track = counted
    try:
        m = execute_motion(robot, W, qa, environment=env, follow_surface=False, start_restarts=0)
    finally:
        mo._track = real
    # the given motion given up, the start without the term, the given motion to the end
    assert calls == [(1, True, 1), (1, False, 0), (1, True, 0)], calls
    settings, tol, lim = ClearanceSettings(), 1e-5, 0.05 * robot.q_span
    path = m.target
    first = mo.solve_ik(robot, path[:, 0], qa, tol=tol, max_iter=20, restarts=0).q
    given, _, _ = real(robot, path, keep_clear(robot, first, path[:, 0], [env], settings, tol, lim), [env], settings,
                       tol, 20, lim, torch.ones(1, dtype=torch.bool), 1.5e-3)
    plain, _, _ = real(robot, path, first, None, settings, tol, 20, lim, None, 1.5e-3)
    lag = [float(torch.linalg.vector_norm(robot.fk(Q).tip - path, dim=-1).max()) for Q in (given, plain)]
    assert min(lag) > 0.04  # both lag: the path leaves the workspace
    assert torch.equal(m.q, given if lag[0] <= lag[1] else plain), lag


def test_a_motion_is_its_own_whatever_shares_its_batch():
    """Three anatomy plans executed in one batch give each the motion it gets alone (its path's
    steps are its own; a shorter one holds its last waypoint until the longest ends, and
    Motion.index trims it): the same steps, configurations to the batched IK's rounding, the same
    readings."""
    from tdcr_torch.planning import load_planner

    pl = load_planner(ROOT / "checkpoints" / "pleural_mlp.ckpt")
    task = pl.task_model()
    k = task.sample_contexts(3, torch.Generator().manual_seed(5))
    W = pl.model(k).double()
    from tdcr_torch.planning.execute import execute_waypoints

    q, _, _ = execute_waypoints(pl.robot, W)
    envs = [task.environment(c) for c in k]
    both = execute_motion(pl.robot, W, q[:, 0], environment=envs)
    ends = (both.waypoint_steps[:, -1] + 1).tolist()
    assert len(set(ends)) > 1  # paths of different lengths
    for i in range(3):
        one = execute_motion(pl.robot, W[i:i + 1], q[i:i + 1, 0], environment=envs[i]).index(0)
        mi = both.index(i)
        assert mi.q.shape == one.q.shape and torch.equal(mi.waypoint_steps, one.waypoint_steps)
        assert torch.equal(mi.target, one.target)
        assert float(pl.robot.q_difference(mi.q, one.q).abs().max()) < 1e-7
        assert abs(float(mi.penetration.max()) - float(one.penetration.max())) < 1e-9
        assert float((mi.tip - one.tip).abs().max()) < 1e-8


def test_only_the_segments_longer_on_the_surface_are_made_finer():
    """``motion_path`` takes a step per segment; ``surface_motion_path`` refines a segment only
    where its steps on the surface exceed the step: on a sphere, a chord that cuts deep (its
    feet spread over an arc 1.3 times as long) is refined, a short one beside it keeps its
    fewest steps, and no step on the surface exceeds 1 mm (the deep chord's uneven feet are
    bridged: resampled along the surface, within 1e-8 m of it)."""
    from tdcr_torch.planning.motion import motion_path, surface_motion_path
    from tdcr_torch.tasks.geometry import Sphere

    W = torch.tensor([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.013, 0.0, 0.0]]], **D)
    path, idx = motion_path(W, torch.tensor([[1e-3, 0.5e-3]], **D))
    assert idx[0].tolist() == [0, 10, 16]
    sph = Sphere(torch.tensor([0.0, 0.0, 0.0], **D), 0.02)
    ang = torch.tensor([-1.4, 1.4, 1.525], **D)  # a deep chord (2.8 rad of arc), then a short one
    W = 0.02 * torch.stack((torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)), -1)[None]
    surf, idx = surface_motion_path(W, [sph], 1e-3)
    steps = torch.linalg.vector_norm(surf[0, 1:] - surf[0, :-1], dim=-1)
    assert float(steps.max()) <= 1e-3 and float(sph.distance(surf[0]).max()) < 1e-8
    arc = 0.02 * (ang[1:] - ang[:-1])
    n = (idx[0, 1:] - idx[0, :-1]).tolist()
    chord0 = float(torch.linalg.vector_norm(W[0, 1] - W[0, 0]))
    assert n[0] >= math.ceil(float(arc[0]) / 1e-3) > math.ceil(chord0 / 1e-3)  # the deep chord: refined
    assert n[1] == math.ceil(float(torch.linalg.vector_norm(W[0, 2] - W[0, 1])) / 1e-3)  # the short one: as it was


def test_where_both_given_starts_are_deep_the_first_random_rank_is_tracked_first():
    """An anatomy plan (the shipped network, the first of the task's contexts drawn with seed 1)
    whose given start keeps the body 6.9 mm outside the cavity and 3.5 mm after the clearance
    term has moved it: neither given motion can be clear, so the first random rank is tracked
    first, and it follows the path clear. The motion is the one the full search keeps (given
    motion, the start without the term, then that rank), to the last bit, with one motion
    tracked instead of three."""
    from tdcr_torch.planning import load_planner
    from tdcr_torch.planning import motion as mo
    from tdcr_torch.planning.execute import execute_waypoints
    from tdcr_torch.tasks.clearance import body_depths

    pl = load_planner(ROOT / "checkpoints" / "pleural_mlp.ckpt")
    task = pl.task_model()
    k = task.sample_contexts(1, torch.Generator().manual_seed(1))
    W = pl.model(k).double()
    q, _, _ = execute_waypoints(pl.robot, W)
    env = task.environment(k[0])
    settings = ClearanceSettings()
    assert float(body_depths(pl.robot, q[:, 0], [env], settings)[0]) > 5e-3
    calls = []
    real = mo._track

    def counted(*a, **kw):
        calls.append(int(a[2].shape[0]))
        return real(*a, **kw)

    mo._track = counted
    try:
        fast = execute_motion(pl.robot, W, q[:, 0], environment=env)
        n_fast = len(calls)
        deep, mo.DEEP = mo.DEEP, float("inf")  # no start is deep: the full search
        try:
            full = execute_motion(pl.robot, W, q[:, 0], environment=env)
        finally:
            mo.DEEP = deep
    finally:
        mo._track = real
    assert n_fast == 1 and len(calls) - n_fast == 3, calls
    assert torch.equal(fast.q, full.q) and torch.equal(fast.penetration, full.penetration)
    assert float(fast.penetration.max()) == 0.0 and float(fast.error.max()) <= 1e-4


def test_a_path_no_candidate_clears_is_laid_off_the_surface():
    """A double-sphere plan (the shipped network, the 29th of 32 contexts drawn with seed 1) whose
    every candidate motion on the surface path keeps the body 0.92 mm inside a sphere (its
    waypoints leave the robot no way around it): the path is laid 0.5 mm off the surface (the
    first of ``STANDOFFS`` that keeps the body out), and the motion follows it with the body
    within 0.5 mm, its steps still at most 1 mm; with ``standoffs=()`` the motion on the
    surface, as before."""
    from tdcr_torch.planning import load_planner
    from tdcr_torch.planning import motion as mo
    from tdcr_torch.planning.execute import execute_waypoints

    pl = load_planner(ROOT / "checkpoints" / "double_sphere_mlp.ckpt")
    task = pl.task_model()
    k = task.sample_contexts(32, torch.Generator().manual_seed(1))[28:29]
    W = pl.model(k).double()
    q, _, _ = execute_waypoints(pl.robot, W)
    env = task.environment(k[0])
    flat = execute_motion(pl.robot, W, q[:, 0], environment=env, standoffs=())
    assert float(flat.penetration.max()) > 8e-4 and float(flat.error.max()) <= 1e-4
    assert float(flat.standoff[0]) == 0.0
    m = execute_motion(pl.robot, W, q[:, 0], environment=env)
    assert float(m.standoff[0]) == mo.STANDOFFS[0] == 5e-4
    assert float(m.penetration.max()) <= 5e-4 and float(m.error.max()) <= 1e-4, (m.penetration.max(), m.error.max())
    steps = torch.linalg.vector_norm(m.target[0, 1:] - m.target[0, :-1], dim=-1)
    assert float(steps.max()) <= 1e-3 + 1e-12
    off = env.distance(m.target[0])  # the path: half a millimetre off the spheres (less near their crease)
    assert float(off.max()) <= 5e-4 + 1e-9 and float(off.median()) >= 5e-4 - 1e-9, (off.min(), off.median(), off.max())
    assert float(env.distance(m.tip[0]).max()) <= 5e-4 + 1e-4


def test_the_standoff_surface_keeps_its_offset_at_a_crease():
    """``motion._Standoff`` of two overlapping spheres, points over the crease where they meet and
    through the tissue: no point of the offset path is nearer the tissue than the standoff (the
    union's signed distance, to 1e-6), most are that far (lifted from the crease itself, a point
    can be farther), and on a single sphere it is the sphere of the radius plus the standoff."""
    from tdcr_torch.planning.motion import _Standoff
    from tdcr_torch.tasks.geometry import Sphere, SphereUnion

    a, b = Sphere([0.0, 0.0, 0.0], 0.013), Sphere([0.0, 0.0, 0.02], 0.013)
    union = SphereUnion([a, b])
    t = torch.linspace(-0.5, 1.5, 81, **D)[:, None]
    for x in (0.016, 0.012, 0.006):  # outside, then through the spheres, over the crease at z = 0.01
        p = torch.cat((x * torch.ones_like(t), torch.zeros_like(t), 0.02 * t), -1)
        for d in (5e-4, 2e-3):
            out, _ = _Standoff(union, d).follow(p)
            depth = union.signed_depth(out)
            assert float(depth.max()) <= -d + 1e-6, (x, d, depth.max())  # never nearer than the standoff
            assert float((depth + d).abs().median()) < 1e-6, (x, d)  # and that far, but at the crease
    for d in (5e-4, 2e-3):
        one, _ = _Standoff(a, d).follow(p[:20])
        assert torch.allclose(torch.linalg.vector_norm(one, dim=-1), torch.full((20,), 0.013 + d, **D), atol=1e-12)


def test_bad_standoffs_are_named():
    """``execute_motion(standoffs=...)``: numbers > 0 in increasing order, else one line naming it."""
    robot = TendonRobot("paper_plane")
    W = robot.fk(torch.tensor([[6.0, 0.0, 0.0, 3.0, 0.0]], **D)).tip[:, None].repeat(1, 2, 1)
    for bad in ((-1e-3,), (2e-3, 1e-3), ("x",)):
        with pytest.raises(ValueError, match="standoffs"):
            execute_motion(robot, W, torch.tensor([[6.0, 0.0, 0.0, 3.0, 0.0]], **D), standoffs=bad)


def test_keep_clear_with_the_tracking_solves_tips_and_jacobians():
    """Given the FK and tip Jacobian at ``q`` (as a tracking IK's solve has them), keep_clear moves
    the same rows to the same configurations as without them, and returns their tips and tip
    Jacobians (those of the re-solves), equal to a fresh FK and Jacobian at the returned ``q``:
    the given ones for the rows it left, the re-solves' for the rows it moved."""
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity
    from tdcr_torch.tasks.clearance import keep_clear

    robot = TendonRobot("paper_plane")
    g = torch.Generator().manual_seed(3)
    near = torch.tensor([[6.0, 0.0, 0.0, 3.0, 0.0]], **D) + 0.2 * torch.rand(4, robot.n_q, generator=g, **D)
    clear = torch.tensor([[0.0, 0.0, 6.0, 3.0, 0.0]], **D) + 0.2 * torch.rand(4, robot.n_q, generator=g, **D)
    q = torch.cat((near, clear))
    fk = robot.fk(q)
    _, J = tip_jacobian_sensitivity(robot, q)
    envs, settings, lim = [_wall()] * 8, ClearanceSettings(), 0.05 * robot.q_span
    plain = keep_clear(robot, q, fk.tip, envs, settings, 1e-5, lim)
    qn, tip, Jn = keep_clear(robot, q, fk.tip, envs, settings, 1e-5, lim, fk=fk, jacobian=J)
    moved = (plain != q).any(-1)
    assert moved[:4].all() and not moved[4:].any(), moved  # the bodies behind the wall moved, the others not
    assert torch.equal(qn, plain)
    tip_f, J_f = tip_jacobian_sensitivity(robot, qn)
    assert torch.allclose(tip, tip_f, atol=1e-13, rtol=0) and torch.allclose(Jn, J_f, atol=1e-12, rtol=0)
    assert torch.equal(tip[4:], fk.tip[4:]) and torch.equal(Jn[4:], J[4:])
