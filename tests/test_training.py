"""One Lightning loop for all models: fit -> checkpoint -> load (weights_only) -> plan."""

import json

import pytest
import torch

from tdcr_torch.cli import main
from tdcr_torch.demos import DatasetWriter
from tdcr_torch.planning import load_planner
from tdcr_torch.robot import load_robot
from tdcr_torch.tasks import load_task


@pytest.fixture(scope="module")
def tiny_eight(tmp_path_factory):
    """24 train + 6 test 'demonstrations': the ideal curves of sampled contexts (fast)."""
    from conftest import ideal_eight_dataset

    return ideal_eight_dataset(tmp_path_factory.mktemp("data") / "eight", seed=0)


CLASSES = {"ridge": "LinearRidge", "kernel_ridge": "RBFKernelRidge", "mlp": "TrajectoryNetwork"}


def _fit(tmp_path, data, kind, extra=()):
    args = ["fit", "--model.model", CLASSES[kind], "--data.data_dir", str(data),
            "--trainer.default_root_dir", str(tmp_path),
            "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"), "--trainer.enable_progress_bar", "false",
            *extra]
    assert main(args) == 0
    ck = sorted((tmp_path / "runs").rglob("last.ckpt"))
    assert len(ck) == 1, ck
    return ck[0]


@pytest.mark.parametrize("kind, extra", [
    ("ridge", ["--trainer.max_epochs", "1", "--model.model.alpha", "0.01"]),
    ("kernel_ridge", ["--trainer.max_epochs", "1", "--model.model.alpha", "0.01", "--model.model.gamma", "10"]),
    ("mlp", ["--trainer.max_epochs", "60", "--model.model.width", "32", "--model.model.standardize", "true",
             "--model.lr", "0.01"]),
])
def test_fit_checkpoint_load_plan(tmp_path, tiny_eight, kind, extra):
    ck = _fit(tmp_path, tiny_eight, kind, extra)
    raw = torch.load(ck, map_location="cpu", weights_only=True)  # plain types only
    assert raw["tdcr"]["kind"] == kind and raw["tdcr"]["task_info"]["task"] == "eight"
    cfg = (ck.parent.parent / "config.yaml").read_text()  # the resolved config, with the seed
    assert "seed_everything: 0" in cfg and f"class_path: tdcr_torch.models.{CLASSES[kind]}" in cfg
    planner = load_planner(ck)  # no class given
    task = load_task("eight")
    k = task.sample_contexts(1, torch.Generator().manual_seed(5))[0]
    plan = planner.plan(k)
    assert plan.waypoints.shape == (9, 3) and plan.q.shape == (9, 5) and plan.executed.shape == (9, 3)
    assert plan.ik_error.max() < 1e-4  # predicted waypoints lie in the workspace and are executed
    ideal = task.ideal_curve(k, 400)
    from tdcr_torch.evaluation import frechet
    from tdcr_torch.tasks import resample_polyline

    err = frechet(plan.waypoints, resample_polyline(ideal, 9)).item()
    assert err < {"ridge": 0.04, "kernel_ridge": 0.02, "mlp": 0.03}[kind], err
    # validation metrics were logged for every model type, under the documented tags, with the
    # values of the fitted model (checked against the checkpoint's own prediction)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from tdcr_torch.training import DemoDataModule

    ev = EventAccumulator(str(ck.parent.parent))
    ev.Reload()
    tags = set(ev.Tags()["scalars"])
    assert {"train/loss", "val/loss", "val/frechet", "val/executed_frechet", "val/ik_error"} <= tags, tags
    dm = DemoDataModule(str(tiny_eight))
    Xv, Tv = dm.val_data
    best_val = min(e.value for e in ev.Scalars("val/frechet"))
    pred = load_planner(ck.parent / "best.ckpt").predict(Xv)
    assert best_val == pytest.approx(frechet(pred, Tv).mean().item(), rel=1e-4)
    assert 0 < ev.Scalars("val/ik_error")[-1].value < 1e-4


def test_closed_form_validation_sees_the_solved_model(tmp_path, tiny_eight):
    """Validation metrics are those of the solved model, and an optimizer (here on the command
    line, as from YAML) does not break a model without parameters."""
    from tdcr_torch.models import LinearRidge
    from tdcr_torch.training import DemoDataModule

    ck = _fit(tmp_path, tiny_eight, "ridge", ["--trainer.max_epochs", "1", "--model.model.alpha", "0.01",
                                              "--model.optimizer", "Adam"])
    dm = DemoDataModule(str(tiny_eight))
    ref = LinearRidge(6, 9, alpha=0.01).fit(*dm.train_data)
    planner = load_planner(ck)
    assert torch.allclose(planner.predict(dm.val_data[0]), ref(dm.val_data[0]), atol=1e-12)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(ck.parent.parent))
    ev.Reload()
    val = ev.Scalars("val/loss")[-1].value
    want = ((ref(dm.val_data[0]) - dm.val_data[1]) ** 2).mean().item()
    assert val == pytest.approx(want, rel=1e-5)
    assert "hp_metric" not in ev.Tags()["scalars"]


def test_optimizer_of_the_network(tmp_path, tiny_eight, capsys):
    """``model.optimizer`` replaces the network's Adam (the module's own configure_optimizers:
    the CLI adds no optimizer arguments of its own, so a top-level --optimizer is refused)."""
    from tdcr_torch.training.cli import run_config

    cli = run_config("eight/mlp", ["--data.data_dir", str(tiny_eight), "--trainer.max_epochs", "1",
                                                      "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
                                                      "--trainer.enable_progress_bar", "false",
                                                      "--model.optimizer", "torch.optim.SGD",
                                                      "--model.optimizer.lr", "0.05"])
    opt = cli.trainer.optimizers[0]
    assert type(opt) is torch.optim.SGD and opt.param_groups[0]["lr"] == 0.05
    ck = torch.load(next((tmp_path / "runs").rglob("last.ckpt")), weights_only=True)
    assert "optimizer" not in ck["hyper_parameters"]
    assert main(["fit", "--config", "eight/mlp", "--data.data_dir", str(tiny_eight), "--optimizer", "Adam"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--optimizer" in err[0]


def test_plan_cli_and_errors(tmp_path, tiny_eight, capsys):
    ck = _fit(tmp_path, tiny_eight, "kernel_ridge", ["--trainer.max_epochs", "1"])
    out = tmp_path / "plan.json"
    ctx = "0.094,0.0,0.125,0.02,0.02,1"
    assert main(["plan", "--ckpt", str(ck), "--context", ctx, "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert len(d["waypoints"]) == 9 and len(d["q"][0]) == 5 and d["max_ik_error"] < 1e-4
    assert main(["plan", "--ckpt", str(ck), "--context", ctx, "--out", str(tmp_path / "plan.csv")]) == 0
    assert (tmp_path / "plan.csv").read_text().splitlines()[0].startswith("waypoint,x,y,z")
    capsys.readouterr()
    assert main(["plan", "--ckpt", str(ck), "--context", "0.1,0.0,0.12"]) == 2
    assert "expected 6 values" in capsys.readouterr().err
    assert main(["plan", "--ckpt", str(ck), "--context", "0.1,a,0.12"]) == 2
    assert main(["plan", "--ckpt", str(tmp_path / "nope.ckpt"), "--context", ctx]) == 2
    # outside the training range: a warning in the output; 0.3 m out is beyond the 0.2 m robot's
    # reach, so the IK misses and the command exits 3 (the plan is still printed)
    assert main(["plan", "--ckpt", str(ck), "--context", "0.3,0.0,0.125,0.02,0.02,1", "--no-motion"]) == 3
    cap = capsys.readouterr()
    assert "outside the training range" in cap.out and json.loads(cap.out)["unreached"]


def test_sweep_selects_on_validation(tmp_path, tiny_eight, capsys):
    import csv

    out = tmp_path / "sweep.csv"
    assert main(["sweep", "--data", str(tiny_eight), "--model", "ridge", "--out", str(out), "--quiet"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [float(r["alpha"]) for r in rows] == [0.01, 0.1, 1.0, 10.0]
    vals = [float(r["val_frechet_m"]) for r in rows]
    sel = [r for r in rows if r["selected"] == "True"]
    assert len(sel) == 1 and float(sel[0]["val_frechet_m"]) == min(vals)
    assert main(["sweep", "--data", str(tiny_eight), "--model", "svm", "--out", str(out), "--quiet"]) == 2


@pytest.mark.parametrize("task_name", ["eight", "double_sphere", "pleural"])
def test_shipped_checkpoints_plan(task_name):
    """Every shipped checkpoint loads (weights_only) and plans a feasible, task-like curve for a
    fresh context."""
    from conftest import ROOT
    from tdcr_torch.demos.generate import context_stream
    from tdcr_torch.evaluation import frechet
    from tdcr_torch.tasks import resample_polyline

    task = load_task(task_name)
    k = context_stream(task, 1, 777, "test")[0]
    for kind in ("ridge", "kernel_ridge", "mlp"):
        planner = load_planner(ROOT / "checkpoints" / f"{task_name}_{kind}.ckpt")
        assert planner.kind == kind and planner.task == task_name
        plan = planner.plan(k, motion=kind == "mlp")  # the motion once per task
        M = task.protocol.keyframes
        assert plan.waypoints.shape == (M, 3) and plan.ik_error.max() < 1e-4
        err = frechet(plan.executed, resample_polyline(task.ideal_curve(k, 400), M)).item()
        assert err < 0.03, (kind, err)
        if plan.motion is not None:
            assert float(plan.motion.max_tip_step) < 2e-3 and float(plan.motion.error.max()) < 1e-4


def test_pipeline_main_job_end_to_end(tmp_path, tiny_eight):
    """The README main job on a small existing dataset: 3 models fitted and tested, a plan per
    model for a new context, the report, figure and summary written."""
    import shutil

    from tdcr_torch.apps.pipeline import run_pipeline

    out = tmp_path / "pipe"
    shutil.copytree(tiny_eight, out / "data" / "eight")
    summary = run_pipeline("eight", out)
    assert set(summary["models"]) == {"ridge", "kernel_ridge", "mlp"}
    for name, r in summary["models"].items():
        assert r["test/ik_error"] < 1e-4 and r["new_context_max_ik_error_m"] < 1e-4
        assert (out / f"plan_{name}.json").exists()
    assert summary["models"]["kernel_ridge"]["test/frechet"] < summary["models"]["ridge"]["test/frechet"]
    assert (out / "report.md").read_text().startswith("# tdcr pipeline: eight")
    assert (out / "pipeline.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text())["task"] == "eight"


@pytest.mark.parametrize("standardize,batch", [(True, None), (False, 32)])
def test_ensemble_equals_separate_loops(standardize, batch):
    """train_ensemble (the experiments' stacked networks) trains each member as train_network
    would alone: same initialisation, batch order and Adam; equal up to float32 rounding."""
    from tdcr_torch.models import TrajectoryNetwork
    from tdcr_torch.training.loop import train_ensemble, train_network

    g = torch.Generator().manual_seed(1)
    E = 3
    K = torch.rand(E, 50, 6, generator=g, dtype=torch.float64)
    K[..., -1] = 1
    T = 0.05 * torch.rand(E, 50, 9, 3, generator=g, dtype=torch.float64)

    def make(e):
        torch.manual_seed(100 + e)
        net = TrajectoryNetwork(6, 9, 2, 32, standardize=standardize)
        net.set_scaling(K[e], T[e])
        return net

    sep = [train_network(make(e), K[e].float(), T[e].float(), lr=0.01, epochs=20, batch_size=batch, seed=7 + e)
           for e in range(E)]
    ens = train_ensemble([make(e) for e in range(E)], K.float(), T.float(), lr=0.01, epochs=20, batch_size=batch,
                         seeds=[7 + e for e in range(E)])
    moved = 0.0
    for e in range(E):
        init = make(e).state_dict()
        for k, v in sep[e].state.items():
            if v.is_floating_point():
                torch.testing.assert_close(ens[e].state[k], v, atol=2e-6, rtol=0)
                moved = max(moved, float((v - init[k]).abs().max()))
    assert moved > 1e-2  # they trained
    with pytest.raises(ValueError, match="train_ensemble"):
        train_ensemble([make(0)], K.float(), T.float(), lr=0.01, epochs=1, seeds=[0])


@pytest.mark.parametrize("config", ["linear_ols", "mlp"])
def test_ablation_line_from_the_command_line(tmp_path, config):
    """The nonlinear task through the user's path: demos generate -> fit a shipped
    configs/ablation/*.yaml -> plan; the plan follows the line's heading."""
    data = tmp_path / "abl"
    assert main(["demos", "generate", "--task", "ablation", "--n", "16", "--seed", "0", "--out", str(data),
                 "--quiet"]) == 0
    assert main(["demos", "generate", "--task", "ablation", "--n", "4", "--seed", "1", "--split", "test",
                 "--out", str(data), "--quiet"]) == 0
    extra = ["--trainer.max_epochs", "150"] if config == "mlp" else []
    assert main(["fit", "--config", f"ablation/{config}", "--data.data_dir", str(data),
                 "--trainer.default_root_dir", str(tmp_path), "--trainer.logger.init_args.save_dir",
                 str(tmp_path / "runs"), "--trainer.enable_progress_bar", "false", *extra]) == 0
    ck = sorted((tmp_path / "runs").rglob("last.ckpt"))[0]
    planner = load_planner(ck)
    task = load_task("ablation")
    k = task.sample_contexts(1, torch.Generator().manual_seed(5))[0]
    plan = planner.plan(k)
    assert plan.waypoints.shape == (9, 3) and plan.q.shape[-1] == 5 and plan.ik_error.max() < 1e-4
    from tdcr_torch.evaluation.metrics import oracle_keyframes

    err = float((plan.waypoints - oracle_keyframes(task, k[None], 9)[0]).norm(dim=-1).mean())
    # measured 10.4 mm (linear_ols) and 6.0 mm (mlp) mean keyframe distance to the ideal line
    assert err < {"linear_ols": 0.02, "mlp": 0.012}[config], err
