"""Training through the robot (issue 12 §3): the configuration-space and execution losses."""

import json
import math

import pytest
import torch

from tdcr_torch.cli import main
from tdcr_torch.robot import TendonRobot, robot_from_dict
from tdcr_torch.robot.ik import solve_ik
from tdcr_torch.training.robot_loss import IKSettings, RobotObjective, tip_mse


def robot_eight_dataset(root, seed: int = 0, n_train: int = 12, n_test: int = 4, T: int = 40):
    """Eight 'demonstrations' whose configurations are real: the ideal curve of a sampled context,
    solved by warm-started IK along it, the recorded tip being FK of the recorded q."""
    from tdcr_torch.demos import DatasetWriter
    from tdcr_torch.robot import load_robot
    from tdcr_torch.planning.execute import execute_waypoints
    from tdcr_torch.tasks import load_task

    task = load_task("eight")
    robot = TendonRobot(load_robot("paper_plane"))
    w = DatasetWriter(root, task, robot.spec)
    g = torch.Generator().manual_seed(seed)
    k = task.sample_contexts(n_train + n_test, g)
    curves = torch.stack([task.ideal_curve(c, T) for c in k])
    q, tip, _ = execute_waypoints(robot, curves, tol=1e-7)
    for i in range(len(k)):
        w.append(t=torch.arange(T, dtype=torch.float64) * 0.05, tip=robot.fk(q[i]).tip, q=q[i], context=k[i],
                 split="train" if i < n_train else "test", seed=seed)
    return root


@pytest.fixture(scope="module")
def robot_eight(tmp_path_factory):
    return robot_eight_dataset(tmp_path_factory.mktemp("data") / "eight")


def three_tendon_robot(n_nodes=11):
    """A non-redundant robot (3 tendons, no insertion or rotation: n_q = 3 = tip dimension), so
    the IK solution is locally unique and finite differences of the solve are the derivative."""
    return TendonRobot(robot_from_dict(dict(
        backbone=dict(length=0.2, outer_radius=0.01, youngs_modulus=2.1e6, poisson_ratio=0.3, n_nodes=n_nodes),
        tendons=[dict(theta=[2 * math.pi * i / 3], distance=[0.01], max_tension=20.0) for i in range(3)])))


def test_keyframe_configurations(robot_eight, plane):
    from tdcr_torch.demos import load_dataset
    from tdcr_torch.demos.dataset import Demo

    ds = load_dataset(robot_eight)
    for d in ds.split("train")[:4]:
        Q = d.keyframe_q(9, rotation=False)
        # FK of the configurations at the keyframes is the keyframes (linear between 20 Hz samples)
        assert float((plane.fk(Q).tip - d.keyframes(9)).norm(dim=-1).max()) < 2e-4
        assert torch.equal(Q[0], d.q[0]) and torch.equal(Q[-1], d.q[-1])
    # beta is interpolated the short way round: 3.1 -> -3.1 passes through ±pi, not 0
    tip = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]], dtype=torch.float64)
    q = torch.tensor([[0.0, 3.1], [0.0, -3.1]], dtype=torch.float64)
    demo = Demo(t=torch.tensor([0.0, 1.0]), tip=tip, q=q, target=tip, context=torch.zeros(1), meta={})
    Q = demo.keyframe_q(3, rotation=True)
    assert abs(abs(float(Q[1, 1])) - math.pi) < 1e-12 and float(Q[1, 1]) < math.pi
    assert torch.allclose(demo.keyframe_q(3, rotation=False)[1], torch.tensor([0.0, 0.0], dtype=torch.float64))


def test_lambda_zero_is_tip_mse(plane):
    g = torch.Generator().manual_seed(0)
    pred, T = torch.randn(4, 9, 3, generator=g, dtype=torch.float64), torch.randn(4, 9, 3, generator=g,
                                                                                 dtype=torch.float64)
    obj = RobotObjective(None, 0.0, 0.0)
    out = obj(pred, T)
    assert not obj.active and set(out) == {"loss", "tip_mse"}
    assert torch.equal(out["loss"], ((pred - T) ** 2).mean())


@pytest.mark.parametrize("mode", ["implicit", "truncated", "unroll"])
def test_gradients_match_finite_differences(mode):
    """d L / d T' of both robot terms (float64) against central differences of the map each mode
    differentiates: the converged solve (implicit; exact here, the robot being non-redundant),
    the K recorded steps from the demonstration's configuration (unroll), those steps from the
    solution held fixed (truncated)."""
    robot = three_tendon_robot(n_nodes=7 if mode != "implicit" else 11)
    q_demo = torch.tensor([[[3.0, 0.5, 1.0], [1.0, 4.0, 0.5]]], dtype=torch.float64)  # (B=1, M=2, 3)
    T = robot.fk(q_demo.reshape(-1, 3)).tip.reshape(1, 2, 3)
    pred = T + torch.tensor([[[1e-3, -2e-3, 5e-4], [-1e-3, 1e-3, 2e-4]]], dtype=torch.float64)
    ik = {"mode": mode, "warm_start": "demo", "tol": 1e-12, "max_iter": 60, "steps": 4}
    obj = RobotObjective(robot, lambda_config=0.3, lambda_exec=2.0, ik=ik)

    p = pred.clone().requires_grad_()
    (g,) = torch.autograd.grad(obj(p, T, q_demo)["loss"], p)
    if mode == "truncated":  # the map it differentiates: the recorded steps from the (fixed) solution
        q_star = solve_ik(robot, pred.reshape(-1, 3), q_demo.reshape(-1, 3), tol=1e-12, max_iter=60, restarts=0).q
        ref = RobotObjective(robot, 0.3, 2.0, {**ik, "mode": "unroll", "warm_start": "cache"}, q_star.reshape(1, 2, 3))

        def loss(p):
            return ref(p, T, q_demo, torch.tensor([0]), update_cache=False)["loss"]
    else:  # implicit: the converged solve; unroll: the K recorded steps from the demonstration's q

        def loss(p):
            return obj(p, T, q_demo)["loss"]
    h = 1e-6
    fd = torch.zeros_like(pred)
    for i in range(pred.numel()):
        e = torch.zeros_like(pred).reshape(-1)
        e[i] = h
        e = e.reshape(pred.shape)
        with torch.no_grad():
            fd.reshape(-1)[i] = (loss(pred + e) - loss(pred - e)) / (2 * h)
    rel = float((g - fd).norm() / fd.norm())
    assert rel < 1e-4, (mode, rel, g, fd)


def test_exec_step_lowers_execution_error_of_unreachable_targets(plane):
    """Waypoints pushed 3 cm beyond the workspace: steps on L_exec alone bring what the robot
    executes closer to the demonstration (the waypoints themselves may stay out of reach: L_exec
    has no gradient along what the robot cannot follow; the tip MSE pulls them back)."""
    q_demo = torch.tensor([[2.0, 0.0, 1.0, 3.0, 0.1], [0.0, 3.0, 2.0, 0.5, 0.09], [1.0, 1.0, 5.0, 0.0, 0.11]],
                          dtype=torch.float64)[None]  # (1, 3, 5)
    T = plane.fk(q_demo[0]).tip[None]
    out_dir = torch.nn.functional.normalize(T - torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64), dim=-1)
    pred = (T + 0.03 * out_dir).clone().requires_grad_()
    obj = RobotObjective(plane, lambda_config=0.0, lambda_exec=1.0, ik={"warm_start": "demo", "max_iter": 60})
    opt = torch.optim.SGD([pred], lr=0.5)
    first = None
    for _ in range(15):
        opt.zero_grad()
        terms = obj(pred, T, q_demo)
        ((terms["loss"] - terms["tip_mse"])).backward()  # the execution term alone
        first = first or (float(terms["exec"].detach()), float(terms["unreachable"]))
        opt.step()
    last = obj(pred.detach(), T, q_demo)
    assert first[1] == 1.0  # all three start out of reach
    assert float(last["exec"]) < 0.5 * first[0], (first, float(last["exec"]))


def test_settings_errors():
    with pytest.raises(ValueError, match=r"^ik\.mode: "):
        IKSettings.from_dict({"mode": "magic"})
    with pytest.raises(ValueError, match=r"^ik\.warm_start: "):
        IKSettings.from_dict({"warm_start": "random"})
    with pytest.raises(ValueError, match=r"^ik\.max_iter: "):
        IKSettings.from_dict({"max_iter": 0})
    with pytest.raises(ValueError, match=r"^ik\.tol: "):
        IKSettings.from_dict({"tol": float("nan")})
    with pytest.raises(ValueError, match=r"^ik\.stepz: unknown"):
        IKSettings.from_dict({"stepz": 3})
    with pytest.raises(ValueError, match=r"^lambda_exec: "):
        RobotObjective(None, 0.0, -1.0)


def _fit_logged(tmp_path, data, config: str, epochs: int):
    """`tdcr fit --config <config>` on ``data`` (a 32-wide network, no executed curves): the last
    checkpoint and its TensorBoard events, loaded."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = tmp_path / "runs"
    args = ["fit", "--config", config, "--data.data_dir", str(data),
            "--trainer.logger.init_args.save_dir", str(runs), "--trainer.enable_progress_bar", "false",
            "--trainer.max_epochs", str(epochs), "--model.executed_every_n_epochs", "0", "--model.model.width", "32"]
    assert main(args) == 0
    ck = sorted(runs.rglob("last.ckpt"))[0]
    ev = EventAccumulator(str(ck.parent.parent))
    ev.Reload()
    return ck, ev


def test_fit_through_the_robot(tmp_path, robot_eight):
    """`tdcr fit --config eight/mlp_robot` trains through the robot: the terms are logged, the
    configuration loss falls, and the checkpoint loads with weights_only and plans."""
    ck, ev = _fit_logged(tmp_path, robot_eight, "eight/mlp_robot", 40)
    tags = set(ev.Tags()["scalars"])
    assert {"train/tip_mse", "train/config", "train/exec", "train/unreachable", "train/ik_error"} <= tags, tags
    cfg = [e.value for e in ev.Scalars("train/config")]
    assert cfg[-1] < 0.5 * cfg[0], cfg
    raw = torch.load(ck, map_location="cpu", weights_only=True)
    assert raw["hyper_parameters"]["lambda_exec"] == 1.0 and raw["hyper_parameters"]["ik"]["mode"] == "implicit"
    from tdcr_torch.planning import load_planner

    plan = load_planner(ck).plan(torch.tensor([0.094, 0.0, 0.125, 0.03, 0.03, 1.0], dtype=torch.float64))
    assert plan.ik_error.max() < 1e-4


def test_robot_loss_bad_config_is_one_line_exit_2(tmp_path, robot_eight, capsys):
    def args(config, *extra):  # the config first: later flags override it
        return ["fit", "--config", config, "--data.data_dir", str(robot_eight), "--trainer.logger.init_args.save_dir",
                str(tmp_path), "--trainer.max_epochs", "1", *extra]

    assert main(args("eight/mlp_robot", "--model.ik", json.dumps({"mode": "magic"}))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ik.mode" in err[0], err
    assert main(args("eight/ridge", "--model.lambda_exec", "1.0")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lambda_config, lambda_exec" in err[0], err


def test_warm_start_with_known_tip_and_jacobian(plane):
    """solve_ik(q0_tip_jacobian=...) skips evaluating them and reaches the same solution, and the
    Jacobian it returns is the one at its solution."""
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    g = torch.Generator().manual_seed(1)
    q = plane.q_lower + (plane.q_upper - plane.q_lower) * (0.2 + 0.6 * torch.rand(16, 5, generator=g,
                                                                                  dtype=torch.float64))
    tip0, J0 = tip_jacobian_sensitivity(plane, q)
    x = tip0 + 2e-3 * torch.randn(16, 3, generator=g, dtype=torch.float64)
    a, Ja = solve_ik(plane, x, q, restarts=0, tol=1e-9, return_jacobian=True)
    b, Jb = solve_ik(plane, x, q, restarts=0, tol=1e-9, return_jacobian=True, q0_tip_jacobian=(tip0, J0))
    assert torch.allclose(a.q, b.q, atol=1e-12) and torch.equal(a.iterations, b.iterations)
    assert torch.allclose(Jb, tip_jacobian_sensitivity(plane, b.q)[1], atol=1e-12)
    with pytest.raises(ValueError, match="q0_tip_jacobian"):
        solve_ik(plane, x, None, q0_tip_jacobian=(tip0, J0))


# ---------------------------------------------------------------- the whole motion and the body (issue 19 §5)

def test_densify_closed_form():
    from tdcr_torch.tasks.base import densify

    x = torch.tensor([[[0.0, 0, 0], [3.0, 0, 0], [3.0, 6.0, 0]]], dtype=torch.float64)
    d = densify(x, 2)
    assert d.shape == (1, 7, 3)
    assert torch.equal(d[0, ::3], x[0])  # the waypoints every (points + 1)-th
    assert torch.allclose(d[0, :, 0], torch.tensor([0.0, 1, 2, 3, 3, 3, 3], dtype=torch.float64))
    assert torch.allclose(d[0, :, 1], torch.tensor([0.0, 0, 0, 0, 2, 4, 6], dtype=torch.float64))
    assert densify(x, 0) is x


def _sphere_through_body(robot, q, depth=2e-3, node=None):
    """A sphere of radius 3 mm about a point ``3 mm - depth`` beside the backbone node ``node``
    (default the middle one) of ``FK(q)``: the body is ``depth`` deep in it there."""
    from tdcr_torch.tasks.geometry import Sphere

    res = robot.fk(q)
    j = res.positions.shape[-2] // 2 if node is None else node
    p, R = res.positions[j], res.rotations[j]
    return Sphere(center=p + (3e-3 - depth) * R[:, 0], radius=3e-3)


def test_body_top_is_body_penetration(plane):
    """The loss's one-FK body reading equals ``tasks.clearance.body_penetration`` (the reports')
    row by row, each row against its own environment, and is differentiable in q."""
    from tdcr_torch.tasks.clearance import body_penetration
    from tdcr_torch.training.robot_loss import body_top

    q = torch.tensor([[2.0, 0.0, 1.0, 3.0, 0.1], [0.0, 3.0, 2.0, 0.5, 0.09], [1.0, 1.0, 5.0, 0.0, 0.11]],
                     dtype=torch.float64)
    envs = [_sphere_through_body(plane, q[0], 2e-3), _sphere_through_body(plane, q[1], -1e-3),
            _sphere_through_body(plane, q[0], 1e-3)]  # row 2: a sphere placed for another row's body
    top = body_top(plane, q, envs)
    ref = torch.stack([body_penetration(plane, q[i:i + 1], e).top[0] for i, e in enumerate(envs)])
    assert torch.allclose(top, ref, atol=1e-15), (top, ref)
    assert abs(float(top[0]) - 2e-3) < 1e-12 and float(top[1]) < 0  # row 1 clear by about 1 mm
    qg = q.clone().requires_grad_()
    body_top(plane, qg, envs).clamp_min(0).sum().backward()
    assert torch.isfinite(qg.grad).all() and float(qg.grad[0].abs().sum()) > 0 and float(qg.grad[1].abs().sum()) == 0


@pytest.mark.parametrize("term", ["body", "motion", "motion_on_surface"])
def test_motion_and_body_gradients_match_finite_differences(term):
    """d L / d T' of L_body and L_motion (float64, implicit IK to 1e-12 from the demonstration's
    configuration) against central differences: the robot is non-redundant, so the converged
    solve is the map differentiated. body: the backbone 2 mm deep in a sphere at the first
    waypoint; motion: one point between two waypoints against a recorded path; on the
    surface: the path laid onto a plane through the tips (the projection's derivative ``I − n nᵀ``
    is exact there)."""
    from tdcr_torch.tasks.geometry import Plane

    robot = three_tendon_robot(n_nodes=11)
    q_demo = torch.tensor([[[3.0, 1.5, 2.0], [2.0, 4.0, 1.5]]], dtype=torch.float64)  # (B=1, M=2, 3), inside the box
    T = robot.fk(q_demo.reshape(-1, 3)).tip.reshape(1, 2, 3)
    q_mid = 0.5 * (q_demo[0, 0] + q_demo[0, 1])
    paths = torch.stack([T[0, 0], robot.fk(q_mid).tip + 1e-3, T[0, 1]])[None]  # (1, 3, 3): one point between
    pred = T + torch.tensor([[[1e-3, -2e-3, 5e-4], [-1e-3, 1e-3, 2e-4]]], dtype=torch.float64)
    ik = {"warm_start": "demo", "tol": 1e-12, "max_iter": 60}
    if term == "body":
        kw = dict(lambda_body=50.0, train_envs=[_sphere_through_body(robot, q_demo[0, 0], 2e-3)])
    else:
        kw = dict(lambda_motion=2.0, motion_points=1, train_paths=paths)
        if term == "motion_on_surface":
            t = torch.stack([T[0, 0], robot.fk(q_mid).tip, T[0, 1]])  # through reachable tips: the laid path is reached
            w = torch.nn.functional.normalize(t[2] - t[0], dim=0)
            h = torch.nn.functional.normalize(torch.linalg.cross(w, t[1] - t[0]), dim=0)
            kw["train_envs"] = [Plane(t.mean(0), w, h)]
    obj = RobotObjective(robot, 0.0, 0.0, ik, **kw)
    idx = torch.tensor([0])

    def loss(p):
        return obj(p, T, q_demo, idx, update_cache=False)["loss"]

    p = pred.clone().requires_grad_()
    out = obj(p, T, q_demo, idx, update_cache=False)
    key = "body" if term == "body" else "motion"
    assert float(out[key].detach()) > 1e-8  # the term is live here
    (g,) = torch.autograd.grad(out["loss"] - out["tip_mse"], p)
    h = 1e-6
    fd = torch.zeros_like(pred)
    for i in range(pred.numel()):
        e = torch.zeros(pred.numel(), dtype=torch.float64)
        e[i] = h
        with torch.no_grad():
            fd.reshape(-1)[i] = ((loss(pred + e.reshape(pred.shape)) - loss(pred - e.reshape(pred.shape)))
                                 - (tip_mse(pred + e.reshape(pred.shape), T) - tip_mse(pred - e.reshape(pred.shape), T))
                                 ) / (2 * h)
    rel = float((g - fd).norm() / fd.norm())
    assert rel < 1e-4, (term, rel, g, fd)


def test_motion_loss_reads_the_executed_path(plane):
    """Reachable waypoints on a straight recorded path: the executed motion is the path, so
    L_motion is the IK's residual (< 1e-16 m²); the recorded path moved by 1 mm gives 1e-6 m²;
    L_exec is read at the waypoints of the denser solve."""
    q = torch.tensor([[2.0, 0.0, 1.0, 3.0, 0.1], [2.2, 0.2, 1.0, 2.8, 0.1], [2.4, 0.4, 1.0, 2.6, 0.1]],
                     dtype=torch.float64)
    T = plane.fk(q).tip[None]  # (1, 3, 3)
    from tdcr_torch.tasks.base import densify

    path = densify(T, 3)
    ik = {"warm_start": "demo", "tol": 1e-10, "max_iter": 40}
    obj = RobotObjective(plane, 0.0, 1.0, ik, lambda_motion=1.0, motion_points=3, train_paths=path)
    out = obj(T.clone(), T, q[None], torch.tensor([0]))
    assert float(out["motion"]) < 1e-16 and float(out["exec"]) < 1e-16
    shifted = RobotObjective(plane, 0.0, 1.0, ik, lambda_motion=1.0, motion_points=3,
                             train_paths=path + torch.tensor([1e-3, 0, 0], dtype=torch.float64))
    m = float(shifted(T.clone(), T, q[None], torch.tensor([0]))["motion"])
    assert abs(m - 1e-6 / 3) < 1e-12, m  # 1 mm in x of three coordinates: (1e-3)^2 / 3


def test_motion_and_body_settings_errors(plane):
    with pytest.raises(ValueError, match=r"^lambda_body: must be a number >= 0"):
        RobotObjective(plane, lambda_body=-1.0)
    with pytest.raises(ValueError, match=r"^lambda_motion: needs"):
        RobotObjective(plane, lambda_motion=1.0)
    with pytest.raises(ValueError, match=r"^lambda_body: needs"):
        RobotObjective(plane, lambda_body=1.0)
    with pytest.raises(ValueError, match=r"^motion_points: "):
        RobotObjective(plane, lambda_motion=1.0, motion_points=-1, train_paths=torch.zeros(1, 3, 3))


def test_fit_for_the_motion_and_the_body(tmp_path, robot_eight):
    """`tdcr fit --config eight/mlp_motion` trains on L_motion and L_body (the recorded paths of
    the data module's demonstrations, the environments of the checkpoint's task): both terms are
    logged and the motion term falls; the checkpoint plans."""
    ck, ev = _fit_logged(tmp_path, robot_eight, "eight/mlp_motion", 30)
    tags = set(ev.Tags()["scalars"])
    assert {"train/tip_mse", "train/motion", "train/body"} <= tags, tags
    mo = [e.value for e in ev.Scalars("train/motion")]
    assert mo[-1] < 0.5 * mo[0], mo
    raw = torch.load(ck, map_location="cpu", weights_only=True)
    assert raw["hyper_parameters"]["lambda_body"] == 100.0 and raw["hyper_parameters"]["motion_points"] == 2
    from tdcr_torch.planning import load_planner

    plan = load_planner(ck).plan(torch.tensor([0.094, 0.0, 0.125, 0.03, 0.03, 1.0], dtype=torch.float64))
    assert plan.ik_error.max() < 1e-4
