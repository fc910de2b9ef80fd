"""Multi-segment robots: tendons that end before the tip (``end``), on every FK path.

The independent reference (``_Independent``) is written here from the equilibrium of the distal
free body, not from the project's code: at every section ``s`` the rod's internal wrench plus
the pull of the tendons that run through ``s`` balances the tip load,

    K_se (v − e3) + Σ_{end_i > s} τ_i t_i = Rᵀ F,
    K_bt u + Σ_{end_i > s} τ_i r_i × t_i = Rᵀ (M + (p_tip − p) × F),   t_i = (v + u × r_i)/|·|,

so the strains follow from the pose and the (unknown) tip position; ``p' = R v, R' = R û`` is
integrated with scipy's DOP853 segment by segment, and the tip position is found by shooting
on it (scipy ``fsolve``). The jump conditions at a termination are implied by the first line,
not imposed, which makes it a check of the project's jump handling on the ODE path.
"""

import math

import numpy as np
import pytest
import torch

from conftest import random_q
from tdcr_torch.robot import TendonRobot, load_robot, robot_from_dict
from tdcr_torch.robot.cosserat_ode import fk_ode
from tdcr_torch.robot.ik import solve_ik, tip_jacobian
from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

scipy_integrate = pytest.importorskip("scipy.integrate")
scipy_optimize = pytest.importorskip("scipy.optimize")


@pytest.fixture(scope="module")
def rao():
    return TendonRobot("rao2021_two_segment")


class _Independent:
    """Straight tendons only (the benchmark robot): ``r_i = d_i [sin θ_i, cos θ_i, 0]``."""

    def __init__(self, spec):
        b = spec.backbone
        self.L = b.length
        self.kse = np.array(b.stiffness_se)
        self.kbt = np.array(b.stiffness_bt)
        assert all(t.is_straight for t in spec.tendons)
        self.r = np.array([[t.distance[0] * math.sin(t.theta[0]), t.distance[0] * math.cos(t.theta[0]), 0.0]
                           for t in spec.tendons])
        self.ends = np.array(spec.tendon_ends)

    def strains(self, tau, nb, mb, guess):
        e3 = np.array([0.0, 0.0, 1.0])

        def eq(x):
            v, u = x[:3], x[3:]
            a = v + np.cross(u, self.r)  # (N, 3)
            t = a / np.linalg.norm(a, axis=1, keepdims=True)
            f = tau[:, None] * t
            return np.concatenate((self.kse * (v - e3) + f.sum(0) - nb,
                                   self.kbt * u + np.cross(self.r, f).sum(0) - mb))

        x, info, ier, msg = scipy_optimize.fsolve(eq, guess, xtol=1e-14, full_output=True)
        assert ier == 1 or np.abs(eq(x)).max() < 1e-11, msg
        return x

    def integrate(self, tau, F, M, p_tip):
        cuts = [0.0, *sorted(set(e for e in self.ends if e < self.L)), self.L]
        y = np.concatenate((np.zeros(3), np.eye(3).reshape(-1)))
        guess = np.array([0, 0, 1.0, 0, 0, 0])
        for a, b in zip(cuts[:-1], cuts[1:]):
            t_act = np.where(self.ends >= b, tau, 0.0)
            state = {"x": guess}

            def rhs(s, y):
                p, R = y[:3], y[3:].reshape(3, 3)
                x = self.strains(t_act, R.T @ F, R.T @ (M + np.cross(p_tip - p, F)), state["x"])
                state["x"] = x
                v, u = x[:3], x[3:]
                uh = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
                return np.concatenate((R @ v, (R @ uh).reshape(-1)))

            sol = scipy_integrate.solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-12, atol=1e-14)
            assert sol.success
            y = sol.y[:, -1]
            guess = state["x"]
        return y[:3]

    def tip(self, tau, F=(0, 0, 0), M=(0, 0, 0), guess=None):
        tau, F, M = (np.asarray(v, dtype=float) for v in (tau, F, M))
        if not F.any() and not M.any():
            return self.integrate(tau, F, M, np.zeros(3))
        g = self.integrate(tau, np.zeros(3), np.zeros(3), np.zeros(3)) if guess is None else guess
        p, info, ier, msg = scipy_optimize.fsolve(lambda P: self.integrate(tau, F, M, P) - P, g, xtol=1e-13,
                                                  full_output=True)
        assert np.abs(self.integrate(tau, F, M, p) - p).max() < 1e-10, msg
        return p


def _spec(**over):
    d = dict(
        backbone=dict(length=0.3, outer_radius=0.0008, youngs_modulus=54e9, poisson_ratio=0.3, n_nodes=61),
        tendons=[dict(theta=[0.0], distance=[0.01], max_tension=10, end=0.13),
                 dict(theta=[2.1], distance=[0.01], max_tension=10, end=0.13),
                 dict(theta=[1.571, 10.0], distance=[0.01], max_tension=10, end=0.22),
                 dict(theta=[-1.571, -10.0], distance=[0.01, -0.01], max_tension=10),
                 dict(theta=[3.0], distance=[0.01], max_tension=10)],
        insertion=dict(enabled=True, min=0.05, max=0.3), rotation=dict(enabled=True))
    d.update(over)
    return robot_from_dict(d)


# ----------------------------------------------------------------------------- the spec


def test_benchmark_robot_spec(rao):
    s = rao.spec
    assert s.backbone.length == 0.4 and s.backbone.outer_radius == 0.0007 and s.backbone.youngs_modulus == 54e9
    assert s.tendon_ends == (0.2, 0.2, 0.2, 0.4, 0.4, 0.4)
    assert [round(t.theta[0] / math.pi * 3) for t in s.tendons] == [0, 2, -2, -1, 1, 3]
    assert s.segments == ((0.0, 0.2, (True,) * 6), (0.2, 0.4, (False,) * 3 + (True,) * 3))
    assert rao.node_counts(81) == (41, 41) and rao.node_counts(161) == (81, 81)
    assert load_robot("rao2021_two_segment") == s


@pytest.mark.parametrize("end, msg", [(0.0, "must be > 0"), (-0.1, "must be > 0"), (0.5, "<= the backbone length"),
                                      ("x", "expected a number")])
def test_end_is_validated_naming_the_field(end, msg):
    d = load_robot("rao2021_two_segment").to_dict()
    d["tendons"][2]["end"] = end
    with pytest.raises(ValueError) as e:
        robot_from_dict(d, source="r.yaml")
    assert "'tendons[2].end'" in str(e.value) and msg in str(e.value) and "\n" not in str(e.value)


def test_end_at_the_tip_is_the_default():
    d = load_robot("paper_plane").to_dict()
    a = robot_from_dict(d)
    d["tendons"][0]["end"] = 0.2
    b = robot_from_dict(d)
    assert b.tendons[0].end is None and a.digest() == b.digest() and len(b.segments) == 1
    r = load_robot("rao2021_two_segment")
    assert robot_from_dict(r.to_dict()) == r  # the ends round-trip


def test_too_few_nodes_for_the_segments(rao):
    with pytest.raises(ValueError, match="n_nodes: a robot with 2 segments needs at least 3 nodes"):
        rao.fk(rao.home(), n_nodes=2)
    assert rao.fk(rao.home(), n_nodes=3).tip[2].item() == pytest.approx(0.4, abs=1e-15)


# ----------------------------------------------------------------------------- the physics


@pytest.mark.parametrize("backend", ["c", "eager"])
def test_slack_segment_one_equals_the_one_segment_robot(backend):
    """Segment-1 tendons slack: the robot is the one-segment robot of the full length with the
    segment-2 tendons alone (every node within 1e-9 m; here to rounding)."""
    two = TendonRobot("rao2021_two_segment", backend=backend)
    d = two.spec.to_dict()
    d["tendons"] = d["tendons"][3:]
    one = TendonRobot(robot_from_dict(d), backend=backend)
    assert len(one.spec.segments) == 1
    g = torch.Generator().manual_seed(0)
    t2 = 5 * torch.rand(16, 3, generator=g, dtype=torch.float64)
    q = torch.cat((torch.zeros(16, 3, dtype=torch.float64), t2), -1)
    for S in (81, 161):
        a, b = two.fk(q, n_nodes=S), one.fk(t2, n_nodes=S)
        assert (a.positions - b.positions).norm(dim=-1).max() < 1e-9
        assert (a.rotations - b.rotations).abs().max() < 1e-9
        assert (a.tendon_lengths[:, 3:] - b.tendon_lengths).abs().max() < 1e-12
        assert (a.u - b.u).abs().max() < 1e-9
        # the slack tendons run the first segment only: their length is the first 0.2 m of material
        assert (a.backbone_length - b.backbone_length).abs().max() < 1e-12


@pytest.mark.parametrize("backend", ["c", "eager", "inductor"])
@pytest.mark.parametrize("tau", [1.0, 4.0])
def test_one_segment_one_tendon_is_an_arc_then_a_line(backend, tau):
    """One segment-1 tendon pulled: constant curvature τ d / EI in segment 1 (stretch 1 − τ/EA),
    straight and unstrained segment 2 (closed form, 1e-9 m)."""
    rob = TendonRobot("rao2021_two_segment", backend=backend)
    q = torch.tensor([tau, 0, 0, 0, 0, 0], dtype=torch.float64)
    res = rob.fk(q, n_nodes=81)
    bb = rob.spec.backbone
    k, v3, d, Ls = tau * 0.01 / bb.stiffness_bt[0], 1 - tau / bb.stiffness_se[2], 0.01, 0.2
    seg1, seg2 = slice(0, 41), slice(41, 81)  # node 40 is the termination (proximal limit)
    assert (res.u[seg1].norm(dim=-1) - k).abs().max() < 1e-12
    assert (res.v[seg1, 2] - v3).abs().max() < 1e-12
    assert res.u[seg2].abs().max() < 1e-15 and (res.v[seg2] - torch.tensor([0, 0, 1.0])).abs().max() < 1e-15
    rad = v3 / k  # tendon at θ = 0 sits on +y: the arc bends towards +y about the x axis
    p1 = torch.tensor([0.0, rad * (1 - math.cos(k * Ls)), rad * math.sin(k * Ls)], dtype=torch.float64)
    t1 = torch.tensor([0.0, math.sin(k * Ls), math.cos(k * Ls)], dtype=torch.float64)
    assert (res.positions[40] - p1).norm() < 1e-9
    assert (res.tip - (p1 + 0.2 * t1)).norm() < 1e-9
    # the pulled tendon's length: its path over the arc (radius rad − d along the inside)
    assert res.tendon_lengths[0].item() == pytest.approx((rad - d) * k * Ls, abs=1e-12)
    # a segment-2 tendon at θ crosses the arc at the offset d cos θ from the neutral axis, then the line
    for i in (3, 4, 5):
        th = rob.spec.tendons[i].theta[0]
        assert res.tendon_lengths[i].item() == pytest.approx((v3 - k * d * math.cos(th)) * Ls + 0.2, abs=1e-12)


def test_fast_path_equals_the_ode_path_on_the_benchmark_robot(rao):
    """Target: 100 random tension vectors (0–5 N) at S = 161, fast path vs fk_ode within 1e-6 m
    at every node (measured here ~2e-11 m)."""
    g = torch.Generator().manual_seed(0)
    q = 5 * torch.rand(100, 6, generator=g, dtype=torch.float64)
    res = rao.fk(q, n_nodes=161)
    ode = fk_ode(rao, q, n_nodes=161)
    assert (res.positions - ode["positions"]).norm(dim=-1).max() < 1e-6
    assert (res.u - ode["u"]).abs().max() < 1e-6
    assert ode["tip_residual"].max() < 1e-8


def test_fast_path_equals_ode_with_insertion_and_hidden_terminations():
    """With insertion the terminations are in material coordinates: a segment inside the base
    has no length and its tendons (ended before the base) do nothing."""
    rob = TendonRobot(_spec())
    q = random_q(rob, 12, seed=2, frac=0.4)
    q[:4, 5] = 0.06  # σ_base = 0.24: both terminations hidden
    q[4:8, 5] = 0.12  # σ_base = 0.18: the one at 0.22 exposed
    res = rob.fk(q)
    ode = fk_ode(rob, q)
    assert (res.positions - ode["positions"]).norm(dim=-1).max() < 1e-6
    # hidden tendons: tension has no effect on the tip, and their exposed length is zero
    q2 = q[:4].clone()
    q2[:, :3] = 7.0
    assert (rob.fk(q2).tip - res.tip[:4]).abs().max() < 1e-15
    assert res.tendon_lengths[:4, :3].abs().max() == 0


def test_independent_implementation_unloaded(rao):
    """The fast path vs the independent scipy solution: tip within 1e-6 m, tensions up to 5 N."""
    ref = _Independent(rao.spec)
    g = torch.Generator().manual_seed(5)
    q = 5 * torch.rand(6, 6, generator=g, dtype=torch.float64)
    q[0] = torch.tensor([5.0, 0, 0, 0, 0, 5.0])  # segment 1 one way, segment 2 the other
    tips = rao.fk(q, n_nodes=81).tip
    for qi, tip in zip(q, tips):
        assert np.abs(ref.tip(qi.numpy()) - tip.numpy()).max() < 1e-6


@pytest.mark.parametrize("tau, force", [
    ([2.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, -0.2, 0.05]),
    ([0.5, 3.0, 1.0, 4.0, 0.0, 2.5], [0.0, 0.18, 0.24]),  # |F| = 0.3 N
])
def test_independent_implementation_loaded_ode(rao, tau, force):
    """fk_ode with a tip force (shooting, jumps at the termination) vs the independent scipy
    solution: tip within 1e-6 m; the shooting converges and reports it."""
    ref = _Independent(rao.spec)
    q = torch.tensor([tau], dtype=torch.float64)
    F = torch.tensor(force, dtype=torch.float64)
    ode = fk_ode(rao, q, tip_force=F, n_nodes=41, time_limit_s=60)
    assert bool(ode["converged"].all()) and ode["message"] == "" and ode["load_fraction"] == 1.0
    expect = ref.tip(np.array(tau), F=np.array(force), guess=ode["tip"][0].numpy())
    assert np.abs(expect - ode["tip"][0].numpy()).max() < 1e-6


# ----------------------------------------------------------------------------- derivatives and IK


@pytest.mark.parametrize("backend", ["c", "eager"])
def test_gradcheck_multi_segment(backend):
    """Gradients vs central differences through the segment grids (helical routing, a tapered
    tendon, insertion across a termination, rotation), the C operators' backward included."""
    d = _spec().to_dict()
    d["backbone"]["n_nodes"] = 9
    rob = TendonRobot(robot_from_dict(d), backend=backend)
    q = torch.tensor([[1.0, 0.4, 2.0, 0.5, 1.5, 0.2, 0.3],  # σ_base = 0.1: both terminations exposed
                      [0.2, 2.5, 0.1, 1.0, 0.3, 0.15, -2.0]],  # σ_base = 0.15: the one at 0.13 hidden
                     dtype=torch.float64, requires_grad=True)
    f = lambda q: (lambda r: (r.tip, r.tendon_lengths, r.rotations[:, -1], r.positions))(rob.fk(q))  # noqa: E731
    assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-7)


def test_operators_pass_opcheck_on_a_segment():
    """The segment-2 strain solve passes the ended tendons as zero tensions: the C operator
    with such inputs passes torch.library.opcheck (schema, fake, autograd registration)."""
    from tdcr_torch.robot._fused import native, ops  # noqa: F401

    if not native.available(torch.float64):
        pytest.skip("no C compiler for the native kernels")
    rob = TendonRobot("rao2021_two_segment")
    g = rob._segment_grids(None, 9, 0)[1]
    parts = [p.expand(-1, 3, -1).contiguous().requires_grad_(True) for p in rob._routing(rob.backend, None, g, 1, 0)]
    tau = (torch.tensor([[1.0, 2, 3, 4, 1, 2], [0, 0, 0, 1, 2, 3], [5, 5, 5, 0, 0, 1]], dtype=torch.float64)
           * g.loaded).requires_grad_(True)
    res = torch.library.opcheck(torch.ops.tdcr.strain_solve, (tau, *parts, rob.kse, rob.kbt, None, 1e-13, 50))
    assert all(v == "SUCCESS" for v in res.values()), res


@pytest.mark.parametrize("backend", ["c", "eager"])
def test_sensitivity_jacobian_matches_autograd(backend):
    """The forward-sensitivity Jacobian (per segment, the distal limit at each termination)
    equals the derivative of the discrete FK to its discretization (1e-6 relative). The
    inductor backend's Jacobian is checked against the eager one in test_kernels.py."""
    rob = TendonRobot(_spec(), backend=backend)
    q = random_q(rob, 16, seed=1, frac=0.4)
    tip, J = tip_jacobian_sensitivity(rob, q)
    tip2, J2 = tip_jacobian(rob, q)
    assert (tip - tip2).abs().max() < 1e-15
    assert (J - J2).abs().max() < 1e-6 * J2.abs().max()
    rao = TendonRobot("rao2021_two_segment", backend=backend)
    q = random_q(rao, 8, seed=3, frac=0.5)
    assert (tip_jacobian_sensitivity(rao, q)[1] - tip_jacobian(rao, q)[1]).abs().max() < 1e-6


@pytest.mark.parametrize("jacobian", ["sensitivity", "autograd"])
def test_ik_on_the_benchmark_robot(rao, jacobian):
    """IK reaches FK-generated targets of the benchmark robot in both Jacobian modes."""
    q = random_q(rao, 12, seed=4, frac=0.5)
    targets = rao.fk(q).tip
    res = solve_ik(rao, targets, jacobian=jacobian)
    assert bool(res.converged.all()), res.error.max()
    assert res.error.max() < 1e-5


# ----------------------------------------------------------------------------- tools on the benchmark robot


def test_cli_fk_and_ik_on_the_benchmark_robot(capsys):
    import json

    from tdcr_torch.cli import main

    assert main(["fk", "--robot", "rao2021_two_segment", "--q", "4,0,0,0,2,0"]) == 0
    fk = json.loads(capsys.readouterr().out)
    target = fk["tip"]
    assert main(["ik", "--robot", "rao2021_two_segment", "--target", ",".join(map(str, target))]) == 0
    ik = json.loads(capsys.readouterr().out)
    assert ik["converged"] and ik["error"] < 1e-5


def test_eight_task_for_the_benchmark_robot_is_reachable():
    """Every corner of eight_rao2021's context box with the largest eight, and random contexts:
    the whole ideal curve is reached by IK to 1e-4 m (the placement's check)."""
    from tdcr_torch.robot.ik import solve_ik_trajectory
    from tdcr_torch.tasks import load_task

    e = load_task("eight_rao2021")
    assert e.robot == "rao2021_two_segment" or getattr(e.robot, "name", None) == "rao2021_two_segment"
    robot = TendonRobot(e.robot)
    ks = []
    for a in (-0.04, 0.04):
        for b in (-0.02, 0.02):
            p = e.plane.from_plane(torch.tensor([a, 0.0, b], dtype=torch.float64))
            ks.append(torch.cat((p, torch.tensor([0.04, 0.04, 1.0], dtype=torch.float64))))
    ks = torch.cat((torch.stack(ks), e.sample_contexts(4, torch.Generator().manual_seed(3))))
    curves = torch.stack([e.ideal_curve(k, 21) for k in ks])
    start = solve_ik(robot, curves[:, 0], restarts=8)
    traj = solve_ik_trajectory(robot, curves[:, 1:], start.q, restarts=8)
    assert max(float(start.error.max()), float(traj.error.max())) < 1e-4


def test_benchmark_robot_demos_fit_plan_and_teleop(tmp_path, capsys):
    """demos -> fit (ridge, and the network through the robot) -> plan on
    configs/tasks/eight_rao2021.yaml, and a teleoperated recording on it (the session's IK
    follows the handle along the curve)."""
    import json

    from tdcr_torch.cli import main
    from tdcr_torch.demos import load_dataset
    from tdcr_torch.tasks import load_task
    from tdcr_torch.teleop.session import TeleopSession

    data = tmp_path / "data"
    assert main(["demos", "generate", "--task", "eight_rao2021", "--n", "8", "--out", str(data), "--quiet"]) == 0
    assert main(["demos", "generate", "--task", "eight_rao2021", "--n", "2", "--split", "test", "--seed", "1",
                 "--out", str(data), "--quiet"]) == 0
    ds = load_dataset(data)
    assert len(ds) == 10 and all(d.meta["task"] == "eight" for d in ds)
    robot = TendonRobot("rao2021_two_segment")
    for d in ds:
        assert float((robot.fk(d.q).tip - d.tip).abs().max()) < 1e-12
    assert main(["fit", "--config", "eight_rao2021/ridge", "--data.data_dir", str(data), "--trainer.default_root_dir",
                 str(tmp_path), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
                 "--trainer.enable_progress_bar", "false"]) == 0
    ck = sorted((tmp_path / "runs").rglob("last.ckpt"))[0]
    # training through the robot (L_config + L_exec through the differentiable IK), two epochs
    assert main(["fit", "--config", "eight_rao2021/mlp_robot", "--data.data_dir", str(data),
                 "--trainer.default_root_dir", str(tmp_path), "--trainer.logger.init_args.save_dir",
                 str(tmp_path / "runs_robot"), "--trainer.enable_progress_bar", "false", "--trainer.max_epochs", "2"]) == 0
    raw = torch.load(sorted((tmp_path / "runs_robot").rglob("last.ckpt"))[0], map_location="cpu", weights_only=True)
    assert all(bool(torch.isfinite(v).all()) for v in raw["state_dict"].values())
    k = ds.contexts("test")[0]
    capsys.readouterr()
    assert main(["plan", "--ckpt", str(ck), "--context=" + ",".join(map(str, k.tolist())),
                 "--out", str(tmp_path / "plan.json")]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert len(plan["waypoints"]) == 9 and max(plan["ik_error"]) < 1e-4
    s = TeleopSession(load_task("eight_rao2021"), tmp_path / "rec", n=1)
    s.record(now=0.0)
    for i, p in enumerate(s.ideal_curve(80)):
        s.set_handle(p)
        s.tick(now=0.05 * (i + 1))
    s.stop()
    rec = load_dataset(tmp_path / "rec")
    assert len(rec) == 1 and rec[0].meta["source"] == "teleoperated"
    # the robot followed the handle: a tick is a few warm-started LM iterations, and a 1.5 mm handle
    # step sometimes needs more on this robot (0.22 mm behind at worst, measured), caught up next tick
    lag = (rec[0].tip - rec[0].target).norm(dim=-1)
    assert float(lag.max()) < 5e-4 and float(lag.median()) < 1e-5


@pytest.mark.parametrize("mode", ["unroll", "truncated", "implicit"])
def test_differentiable_ik_on_the_benchmark_robot(rao, mode):
    """Every backward mode of the differentiable IK through the segment-wise FK: for reachable
    targets the executed tip follows the target, d tip / d target = I to the mode's accuracy
    (measured with 24 steps: implicit 2e-8; unroll 1.5e-5; truncated, the last 24 damped steps
    from the solution, 1.4e-3, approaching I geometrically in the steps: 3.3e-2 with 12)."""
    from tdcr_torch.robot.ik import ik_unrolled

    q = random_q(rao, 3, seed=6, frac=0.4)
    targets = rao.fk(q).tip.detach().requires_grad_(True)
    q0 = (q + 0.05 * torch.randn(q.shape, generator=torch.Generator().manual_seed(7), dtype=q.dtype)).clamp(0, 10)
    sol, tip = ik_unrolled(rao, targets, q0 if mode == "unroll" else None, steps=24, backward_mode=mode,
                           with_tip=True)
    assert (tip - targets).norm(dim=-1).max() < 1e-4
    J = torch.stack([torch.autograd.grad(tip[:, k].sum(), targets, retain_graph=True)[0] for k in range(3)], 1)
    tol = {"implicit": 1e-6, "unroll": 1e-4, "truncated": 1e-2}[mode]
    assert (J - torch.eye(3, dtype=J.dtype)).abs().max() < tol, J
