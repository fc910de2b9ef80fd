"""Plug-in tasks (issue 23): a Task subclass in the user's own module, named by class path in the
task YAML, through demos -> fit -> plan -> evaluate from the command line; the worked example is
the one in docs/tasks.md, copied from there."""

import json
import re
import sys

import pytest
import torch
import yaml

from conftest import ROOT
from tdcr_torch.cli import main


def _example(tmp_path):
    text = (ROOT / "docs" / "tasks.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert len(code.strip().splitlines()) < 80  # the documented promise
    pkg = tmp_path / "plugins" / "my_lab"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "suture.py").write_text(code)
    cfg = tmp_path / "my_suture.yaml"
    cfg.write_text(yaml.safe_dump({"task": {"class_path": "my_lab.suture.SutureTask", "init_args": {"bites": 3}},
                                   "robot": "paper_plane", "protocol": {"n_train": 12, "n_test": 4, "keyframes": 9}}))
    return tmp_path / "plugins", cfg


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    path, cfg = _example(tmp_path)
    monkeypatch.syspath_prepend(str(path))
    yield cfg
    for m in [m for m in sys.modules if m == "my_lab" or m.startswith("my_lab.")]:
        del sys.modules[m]


def test_plugin_task_demos_fit_plan_evaluate(tmp_path, plugin, capsys):
    from tdcr_torch.planning import load_planner
    from tdcr_torch.tasks import load_task

    task = load_task(plugin)
    assert task.name == "suture" and task.bites == 3 and task.context_names[-1] == "bias"
    data = tmp_path / "data"
    assert main(["demos", "generate", "--task", str(plugin), "--protocol", "--out", str(data), "--quiet"]) == 0
    assert main(["fit", "--config", "eight/ridge", "--data.data_dir", str(data), "--trainer.default_root_dir",
                 str(tmp_path), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"),
                 "--trainer.enable_progress_bar", "false"]) == 0
    ck = sorted((tmp_path / "runs").rglob("last.ckpt"))[0]
    raw = torch.load(ck, map_location="cpu", weights_only=True)
    assert raw["tdcr"]["task_info"]["task_config"]["task"]["class_path"] == "my_lab.suture.SutureTask"
    k = task.sample_contexts(1, torch.Generator().manual_seed(3))[0]
    capsys.readouterr()
    assert main(["plan", "--ckpt", str(ck), "--context", ",".join(map(str, k.tolist())),
                 "--out", str(tmp_path / "plan.json")]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert len(plan["waypoints"]) == 9 and max(plan["ik_error"]) < 1e-4
    planner = load_planner(ck)
    assert type(planner.task_model()).__name__ == "SutureTask"
    assert main(["evaluate", "--ckpt", str(ck), "--data", str(data), "--out", str(tmp_path / "eval.json")]) == 0
    ev = json.loads((tmp_path / "eval.json").read_text())
    scores = [c["score"] for c in ev["contexts"]]
    # the default metric with its oracle floor (the ideal zig-zag's 9 keyframes miss its corners:
    # 6 mm); ridge at D = 12 measured 15.5 mm mean
    assert ev["metric"] == "keyframe_frechet" and 0 < ev["oracle_floor"]["mean"] < ev["mean"] < 0.025, ev["mean"]
    assert len(scores) == 4 and ev["unreached"] == 0
    # the class gone: loading the checkpoint is one line naming the field, exit 2
    sys.modules.pop("my_lab.suture", None)
    sys.modules.pop("my_lab", None)
    sys.path.remove(str(plugin.parent / "plugins"))
    capsys.readouterr()
    assert main(["plan", "--ckpt", str(ck), "--context", ",".join(map(str, k.tolist()))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task.class_path" in err[0] and "my_lab.suture.SutureTask" in err[0], err


@pytest.mark.parametrize("spec, field", [
    ({"class_path": "no_such_lab.Task"}, "task.class_path"),
    ({"class_path": "json.JSONDecoder"}, "task.class_path"),
    ({"class_path": "my_lab.suture.SutureTask", "init_args": {"bites": 0}}, "bites"),
    ({"class_path": "my_lab.suture.SutureTask", "init_args": {"colour": 1}}, "colour"),
    ({"class_path": "my_lab.suture.SutureTask", "extra": 1}, "task"),
])
def test_plugin_task_config_errors(tmp_path, plugin, capsys, spec, field):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"task": spec, "robot": "paper_plane"}))
    assert main(["demos", "generate", "--task", str(bad), "--n", "1", "--out", str(tmp_path / "d"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"'{field}'" in err[0] and str(bad) in err[0], err


def test_plugin_task_teleoperated(tmp_path, plugin):
    """`tdcr teleop`'s session records a plug-in task's demonstration, and the dataset rebuilds
    the plug-in class from the recorded config."""
    from tdcr_torch.demos import load_dataset
    from tdcr_torch.tasks import load_task
    from tdcr_torch.teleop import TeleopSession

    s = TeleopSession(load_task(plugin), tmp_path / "rec", n=1)
    s.record(now=0.0)
    for i, p in enumerate(s.ideal_curve(60)):
        s.set_handle(p)
        s.tick(now=0.05 * (i + 1))
    s.stop()
    assert s.done
    ds = load_dataset(tmp_path / "rec")
    assert len(ds) == 1 and ds.task_name == "suture" and type(ds.task()).__name__ == "SutureTask"
    d = list(ds)[0]
    assert float((d.tip - d.target).norm(dim=-1).max()) < 1e-4  # the robot followed the handle
