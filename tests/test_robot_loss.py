"""Training through the robot (issue 12 §3): the configuration-space and execution losses."""

import json
import math

import pytest
import torch

from tdcr_torch.cli import main
from tdcr_torch.robot import TendonRobot, robot_from_dict
from tdcr_torch.robot.ik import solve_ik
from tdcr_torch.training.robot_loss import IKSettings, RobotObjective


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


def test_fit_through_the_robot(tmp_path, robot_eight):
    """`tdcr fit --config eight/mlp_robot` trains through the robot: the terms are logged, the
    configuration loss falls, and the checkpoint loads with weights_only and plans."""
    runs = tmp_path / "runs"
    args = ["fit", "--config", "eight/mlp_robot", "--data.data_dir", str(robot_eight),
            "--trainer.logger.init_args.save_dir", str(runs), "--trainer.enable_progress_bar", "false",
            "--trainer.max_epochs", "40", "--model.executed_every_n_epochs", "0", "--model.model.width", "32"]
    assert main(args) == 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ck = sorted(runs.rglob("last.ckpt"))[0]
    ev = EventAccumulator(str(ck.parent.parent))
    ev.Reload()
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
