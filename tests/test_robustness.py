"""What a real user hits: bounds, exit statuses, unwritable outputs, bad checkpoints, Ctrl-C,
resuming, quiet output, DDP on two CPU processes, and the package installed from a wheel."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import ROOT, ideal_eight_dataset
from tdcr_torch.cli import main
from tdcr_torch.demos import DatasetWriter, load_dataset
from tdcr_torch.robot import TendonRobot, load_robot
from tdcr_torch.tasks import load_task

CLASSES = {"ridge": "LinearRidge", "kernel_ridge": "RBFKernelRidge", "mlp": "TrajectoryNetwork"}


def _one_error_line(capsys, *needles):
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("tdcr: error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])
    return err[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """24 train + 6 test ideal-curve demonstrations of the eight."""
    return ideal_eight_dataset(tmp_path_factory.mktemp("robust") / "eight", seed=1)


def _fit(tmp_path, data, kind="ridge", extra=()):
    runs = tmp_path / "runs"
    args = ["fit", "--model.model", CLASSES[kind], "--data.data_dir", str(data),
            "--trainer.logger.init_args.save_dir", str(runs), "--trainer.enable_progress_bar", "false",
            "--trainer.max_epochs", "1", *extra]
    assert main(args) == 0
    return sorted(runs.rglob("best.ckpt"))[-1]


# ---------------------------------------------------------------- bounds and exit statuses
@pytest.mark.parametrize("q", ["-5,0,0,0,0", "25,0,0,0,0", "1e9,0,0,0,0"])
def test_fk_rejects_tensions_outside_bounds(q, capsys):
    assert main(["fk", "--robot", "paper_plane", f"--q={q}"]) == 2
    _one_error_line(capsys, "--q", "tau1", "outside [0, 20] N")


def test_fk_bounds_in_the_api_and_opt_out(capsys):
    robot = TendonRobot("paper_plane")
    q = torch.tensor([0.0, 0.0, 21.0, 0.0, 0.0], dtype=torch.float64)
    with pytest.raises(ValueError, match="tau3 = 21 N outside"):
        robot.fk(q)
    assert robot.fk(q, check_bounds=False).converged  # research opt-out computes it
    assert main(["fk", "--robot", "paper_plane", "--q=25,0,0,0,0", "--unbounded"]) == 0
    assert json.loads(capsys.readouterr().out)["converged"]


@pytest.mark.parametrize("argv, needle", [
    (["ik", "--robot", "paper_plane", "--target", "0,0,0.19", "--tol", "-1"], "--tol"),
    (["ik", "--robot", "paper_plane", "--target", "0,0,0.19", "--tol", "nan"], "--tol"),
    (["ik", "--robot", "paper_plane", "--target", "0,0,0.19", "--max-iter", "0"], "--max-iter"),
    (["fk", "--robot", "paper_plane", "--q", "0,0,0,0,0", "--nodes", "0"], "--nodes"),
    (["demos", "generate", "--task", "eight", "--n", "1", "--level", "1e6", "--out", "unused"], "--level"),
    (["demos", "generate", "--task", "eight", "--n", "1", "--persona", "bogus", "--out", "unused"], "--persona"),
])
def test_bad_numbers_rejected(argv, needle, capsys):
    assert main(argv) == 2
    _one_error_line(capsys, needle)


def test_ik_unreachable_exits_3_with_json(capsys):
    assert main(["ik", "--robot", "paper_plane", "--target", "0,0,0.5"]) == 3
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["converged"] is False and out["error"] > 0.2
    assert "not reached" in cap.err


def test_plan_unreached_exits_3_and_names_waypoints(tmp_path, tiny, capsys):
    ck = _fit(tmp_path, tiny)
    out = tmp_path / "far.json"
    capsys.readouterr()
    # a start point 1 m away: the predicted waypoints leave the workspace
    assert main(["plan", "--ckpt", str(ck), "--context", "1.0,0,1.0,0.02,0.02,1", "--out", str(out),
                 "--no-motion"]) == 3  # the waypoints' exit 3 (the motion's: tests/test_motion.py)
    d = json.loads(out.read_text())
    assert d["unreached"] and d["max_ik_error"] > 1e-4 and d["ik_tol"] == 1e-5
    assert all(d["ik_error"][i] > 1e-5 for i in d["unreached"])
    assert "not reached" in capsys.readouterr().err


# ---------------------------------------------------------------- outputs that cannot be written
def test_unwritable_outputs_one_line(tmp_path, tiny, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    ck = _fit(tmp_path, tiny)
    capsys.readouterr()
    cases = [
        (["plan", "--ckpt", str(ck), "--context", "0.094,0,0.125,0.02,0.02,1", "--out", str(blocker / "p.json")],
         "--out"),
        (["demos", "generate", "--task", "eight", "--n", "1", "--out", str(blocker / "d")], "--out"),
        (["sweep", "--data", str(tiny), "--model", "ridge", "--out", str(blocker / "s.csv"), "--quiet"], "--out"),
        (["pipeline", "--out", str(blocker / "p")], "--out"),
        (["fit", "--config", "eight/ridge", "--data.data_dir", str(tiny), "--trainer.logger.init_args.save_dir",
          str(blocker / "runs")], "save_dir"),
        (["test", "--config", "eight/ridge", "--data.data_dir", str(tiny), "--ckpt_path", str(ck),
          "--out", str(blocker / "t")], "--out"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        _one_error_line(capsys, needle, "cannot write")


def test_demos_show_unwritable_figure_still_prints(tmp_path, tiny, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["demos", "show", str(tiny), "--png", str(blocker / "d.png"), "--panels", "1"]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["png"] is None and out["splits"] == {"train": 24, "test": 6}
    assert "warning: figure skipped" in cap.err


# ---------------------------------------------------------------- checkpoints
def test_test_and_predict_checkpoint_errors(tmp_path, tiny, capsys, monkeypatch):
    ck = _fit(tmp_path, tiny, "ridge")
    monkeypatch.chdir(tmp_path)
    base = ["--config", "eight/ridge", "--data.data_dir", str(tiny)]
    trunc = tmp_path / "trunc.ckpt"
    trunc.write_bytes(ck.read_bytes()[:2000])
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "epoch": 3}, foreign)
    other_task = tmp_path / "other_task.ckpt"
    raw = torch.load(ck, weights_only=True)
    raw["tdcr"]["task_info"]["task"] = "double_sphere"
    torch.save(raw, other_task)
    capsys.readouterr()
    cases = [
        (["test", *base], "needs --ckpt_path"),
        (["predict", *base], "needs --ckpt_path"),
        (["test", *base, "--ckpt_path", str(tmp_path / "missing.ckpt")], "not found"),
        (["test", *base, "--ckpt_path", str(trunc)], "not a readable tdcr checkpoint"),
        (["predict", *base, "--ckpt_path", str(foreign)], "not a tdcr checkpoint"),
        (["test", "--config", "eight/mlp", "--data.data_dir", str(tiny), "--ckpt_path", str(ck)],
         "holds a ridge model, but the config asks for mlp"),
        (["test", *base, "--ckpt_path", str(other_task)], "trained on the double_sphere task"),
        (["fit", *base, "--model.model.alhpa", "0.1"], "alhpa"),
        (["fit", *base, "--trainer.max_epoch", "3"], "max_epoch"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        _one_error_line(capsys, needle)
    assert not (tmp_path / "runs" / "eight_ridge").exists()  # no version_N from a failed command
    # planner side: the same checks, naming --ckpt
    from tdcr_torch.planning import load_planner

    with pytest.raises(ValueError, match="holds a ridge model"):
        load_planner(ck, kind="mlp")
    with pytest.raises(ValueError, match="not a readable"):
        load_planner(trunc)


def test_test_results_go_to_the_fit_run_folder(tmp_path, tiny, capsys):
    ck = _fit(tmp_path, tiny, "kernel_ridge")
    run = ck.parent.parent
    before = sorted(p.name for p in run.parent.iterdir())
    assert main(["test", "--config", "eight/kernel_ridge", "--data.data_dir", str(tiny), "--ckpt_path", str(ck),
                 "--trainer.enable_progress_bar", "false"]) == 0
    m = json.loads((run / "test_metrics.json").read_text())
    assert m["split"] == "test" and 0 < m["metrics"]["test/frechet"] < 0.02
    assert (run / "config.yaml").read_text().count("fit") >= 0 and (run / "test_config.yaml").exists()
    assert main(["predict", "--config", "eight/kernel_ridge", "--data.data_dir", str(tiny), "--ckpt_path", str(ck),
                 "--trainer.enable_progress_bar", "false", "--out", str(tmp_path / "pred")]) == 0
    p = json.loads((tmp_path / "pred" / "predictions.json").read_text())
    assert p["split"] == "test" and len(p["contexts"]) == 6 and len(p["contexts"][0]) == 6
    assert p["shape"] == [6, 9, 3]
    assert sorted(p.name for p in run.parent.iterdir()) == before  # no new version_N


def test_last_checkpoint_is_last_epoch_and_resumes(tmp_path, tiny):
    extra = ["--trainer.max_epochs", "6", "--model.model.width", "16", "--model.lr", "0.05"]
    ck = _fit(tmp_path, tiny, "mlp", extra)
    last = ck.parent / "last.ckpt"
    raw = torch.load(last, weights_only=True)
    assert raw["epoch"] == 5, raw["epoch"]  # the sixth (last) epoch, whichever was best
    best = torch.load(ck, weights_only=True)
    assert best["epoch"] <= 5
    runs = tmp_path / "runs"
    assert main(["fit", "--model.model", "TrajectoryNetwork", "--data.data_dir", str(tiny),
                 "--trainer.logger.init_args.save_dir", str(runs), "--trainer.enable_progress_bar", "false",
                 "--model.model.width", "16", "--model.lr", "0.05", "--trainer.max_epochs", "9",
                 "--ckpt_path", str(last)]) == 0
    newest = sorted(runs.rglob("last.ckpt"), key=lambda p: p.stat().st_mtime)[-1]
    assert newest != last and torch.load(newest, weights_only=True)["epoch"] == 8


# ---------------------------------------------------------------- processes
def _env():
    return {**os.environ, "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}


def test_ctrl_c_keeps_finished_demonstrations(tmp_path):
    """60 demonstrations are tracked as a batch of 50, then one of 10; Ctrl-C during the second
    keeps all 50 of the first (and any of the second already finished) and says how many."""
    out = tmp_path / "eight"
    p = subprocess.Popen([sys.executable, "-m", "tdcr_torch.cli", "demos", "generate", "--task", "eight", "--n", "60",
                          "--out", str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(),
                         # a test runner started in the background inherits SIGINT ignored, and Python
                         # then installs no Ctrl-C handler: give the child the default disposition
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    while time.time() - t0 < 300 and p.poll() is None and len(list(out.glob("demos/*.npz"))) < 50:
        time.sleep(0.02)
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    n = len(load_dataset(out))
    assert 50 <= n < 60
    assert f"interrupted: {n} demonstrations of this run saved" in stderr, stderr


def test_quiet_by_default(tmp_path, tiny):
    r = subprocess.run([sys.executable, "-m", "tdcr_torch.cli", "fit", "--config", "eight/ridge", "--data.data_dir",
                        str(tiny), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
                        "--trainer.enable_progress_bar", "false"], capture_output=True, text=True, env=_env(),
                       timeout=300)
    assert r.returncode == 0, r.stderr
    noise = ("💡", "GPU available", "TPU available", "LightningCLI's args", "Deprecat", "deprecated", "Seed set",
             "configure_optimizers", "does not have many workers")
    assert not [n for n in noise if n in r.stderr + r.stdout], r.stderr
    r = subprocess.run([sys.executable, "-m", "tdcr_torch.cli", "sweep", "--data", str(tiny), "--model", "ridge",
                        "--out", str(tmp_path / "s.csv"), "--quiet"], capture_output=True, text=True, env=_env(),
                       timeout=300)
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr


@pytest.mark.slow
def test_ddp_two_cpu_processes_all_models(tmp_path, tiny):
    """``--trainer.strategy ddp --trainer.devices 2 --trainer.accelerator cpu`` (gloo) trains every
    model; the closed-form fit equals the single-process one."""
    from tdcr_torch.models import LinearRidge
    from tdcr_torch.planning import load_planner
    from tdcr_torch.training import DemoDataModule

    for kind, extra in (("ridge", []), ("kernel_ridge", []),
                        ("mlp", ["--trainer.max_epochs", "4", "--model.model.width", "16"])):
        runs = tmp_path / kind
        r = subprocess.run([sys.executable, "-m", "tdcr_torch.cli", "fit", "--model.model", CLASSES[kind],
                            "--data.data_dir", str(tiny), "--trainer.logger.init_args.save_dir", str(runs),
                            "--trainer.enable_progress_bar", "false", "--trainer.strategy", "ddp",
                            "--trainer.devices", "2", "--trainer.accelerator", "cpu", "--trainer.max_epochs", "1",
                            *extra], capture_output=True, text=True, env=_env(), timeout=400, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        last = list(runs.rglob("last.ckpt"))
        assert len(last) == 1, list(runs.rglob("*"))
        planner = load_planner(last[0])
        if kind == "ridge":
            dm = DemoDataModule(str(tiny))
            ref = LinearRidge(6, 9, alpha=0.1).fit(*dm.train_data)
            assert torch.allclose(planner.predict(dm.val_data[0]), ref(dm.val_data[0]), atol=1e-12)
        if kind == "mlp":
            assert torch.load(last[0], weights_only=True)["epoch"] == 3


@pytest.mark.slow
def test_wheel_install_loads_shipped_files(tmp_path):
    """Built as a wheel and imported from another folder, the shipped robots, tasks and model
    configs load (importlib.resources)."""
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(wheels), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    whl = next(wheels.glob("tdcr_torch-*.whl"))
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(whl)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    code = ("import tdcr_torch, pathlib; from tdcr_torch.robot import TendonRobot; from tdcr_torch.tasks import "
            "load_task; from tdcr_torch.utils.resources import shipped_config; "
            f"assert pathlib.Path(tdcr_torch.__file__).is_relative_to({str(target)!r}), tdcr_torch.__file__; "
            "r = TendonRobot('paper_plane', backend='eager'); t = load_task('eight'); p = load_task('pleural'); "
            "c = shipped_config('eight/mlp'); assert c and c.is_file(); "
            "assert TendonRobot('paper_pleural', backend='eager').n_q == 5; print('ok', r.n_q, t.name)")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=elsewhere,
                       env={**_env(), "PYTHONPATH": str(target)})
    assert r.returncode == 0 and r.stdout.startswith("ok 5 eight"), r.stderr[-2000:]


def test_fit_rejects_out_and_bad_thread_setting(tmp_path, tiny, capsys, monkeypatch):
    assert main(["fit", "--config", "eight/ridge", "--data.data_dir", str(tiny), "--out", str(tmp_path / "o")]) == 2
    _one_error_line(capsys, "--out", "only for validate/test/predict")
    monkeypatch.setenv("TDCR_MIN_WORK_PER_THREAD", "lots")
    assert main(["fk", "--robot", "paper_plane", "--q", "0,0,0,0,0"]) == 2
    _one_error_line(capsys, "TDCR_MIN_WORK_PER_THREAD")


def test_threads_for_work_size(monkeypatch):
    from tdcr_torch.utils.threads import threads_for

    n = torch.get_num_threads()
    with threads_for(10) as used:
        assert used == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == n
    with threads_for(10**9) as used:
        assert used == n
    monkeypatch.setenv("TDCR_MIN_WORK_PER_THREAD", "1")
    with threads_for(n) as used:
        assert used == n
