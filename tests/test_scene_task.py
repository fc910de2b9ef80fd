"""The scene task (issue 23 §2): defined in YAML alone, no ideal curve; refused by the scripted
demonstrator, recorded over the UDP device protocol by `tdcr teleop --headless`, trained, planned
and evaluated against the held-out recordings."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from conftest import ROOT
from test_teleop import _free_port, _read_event
from tdcr_torch.cli import main
from tdcr_torch.demos import load_dataset
from tdcr_torch.tasks import load_task
from tdcr_torch.teleop.protocol import play

UP = torch.tensor([-0.2528, 0.9135, 0.3186], dtype=torch.float64)  # the patch's vertical (configs/tasks/scene.yaml)


def _trace(task, kappa, n=60, length=0.02):
    """What the person in this test does: from the start, 2 cm up over the nodule along a great
    circle (m, robot frame)."""
    sph = task.environment(kappa).spheres[0]
    u = (task.start(kappa) - sph.center) / sph.radius
    v = UP - (UP @ u) * u
    v = v / v.norm()
    a = torch.linspace(0, length / sph.radius, n, dtype=torch.float64)
    return sph.center + sph.radius * (torch.cos(a)[:, None] * u + torch.sin(a)[:, None] * v)


def test_scene_context_placement_and_refusals(tmp_path, capsys):
    task = load_task("scene")
    assert task.name == "scene" and not task.has_ideal_curve
    assert task.context_names == ["p_ref.x", "p_ref.y", "p_ref.z", "offset.x", "offset.y", "offset.z", "s", "bias"]
    k = task.sample_contexts(8, torch.Generator().manual_seed(0))
    for kk in k:
        env = task.environment(kk)
        sph = env.spheres[0]
        c0 = torch.tensor([0.1242, -0.0274, 0.1052], dtype=torch.float64)
        torch.testing.assert_close(sph.center, c0 + kk[3:6], atol=1e-15, rtol=0)  # scaled about its own centre
        assert sph.radius == pytest.approx(0.02 * float(kk[6]), abs=1e-15)
        assert float(env.distance(task.start(kk)[None])) < 1e-12  # the start lies on the placed scene
    with pytest.raises(ValueError, match="no ideal curve"):
        task.ideal_curve(k[0])
    assert main(["demos", "generate", "--task", "scene", "--n", "2", "--out", str(tmp_path / "d"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--task" in err[0] and "tdcr teleop" in err[0], err


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("fields"), "fields"),
    (lambda d: d["placement"].update(scale="offset"), "placement.scale"),
    (lambda d: d.update(start="s"), "start"),
    (lambda d: d["environment"].update(plane={"origin": [0, 0, 0], "width": [1, 0, 0], "height": [0, 1, 0]}),
     "environment"),
    (lambda d: d["environment"]["spheres"][0].update(radius=-1), "environment.spheres[0].radius"),
    (lambda d: d["fields"][1].update(name="p_ref"), "fields[1].name"),
    (lambda d: d["fields"][2].update(low=[2.0]), "fields[2].high"),
])
def test_scene_config_errors_name_the_field(tmp_path, mutate, field):
    d = yaml.safe_load((ROOT / "configs" / "tasks" / "scene.yaml").read_text())
    mutate(d)
    p = tmp_path / "bad_scene.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ValueError) as e:
        load_task(p)
    msg = str(e.value)
    assert f"'{field}'" in msg and str(p) in msg and "\n" not in msg, msg


def _record(tmp_path, out, n, split, seed, script=False):
    """Record ``n`` traces with ``tdcr teleop --headless``, each streamed over UDP by the
    protocol's ``play`` or, with ``script``, by ``scripts/teleop_send.py --csv`` itself."""
    task = load_task("scene")
    proc = subprocess.Popen([sys.executable, "-m", "tdcr_torch.cli", "teleop", "--task", "scene", "--out", str(out),
                             "--n", str(n), "--headless", "--port", str(_free_port()), "--udp-port", "0", "--rate",
                             "60", "--split", split, "--seed", str(seed)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        ready = _read_event(proc)
        host, port = ready["udp"]
        for _ in range(n):
            ctx = _read_event(proc)
            assert ctx["event"] == "context"
            path = _trace(task, torch.tensor(ctx["kappa"], dtype=torch.float64))
            if script:
                csv = tmp_path / "trace.csv"
                np.savetxt(csv, path.numpy(), delimiter=",")
                sent = subprocess.run([sys.executable, str(ROOT / "scripts" / "teleop_send.py"), "--csv", str(csv),
                                       "--host", host, "--port", str(port), "--rate", "60"],
                                      capture_output=True, text=True, timeout=120)
                assert sent.returncode == 0, sent.stderr
            else:
                play(path.tolist(), host, port, rate_hz=60, settle_s=0.4)
            while (e := _read_event(proc))["event"] != "saved":
                assert e["event"] == "record", e
        assert _read_event(proc)["event"] == "done"
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_scene_recorded_over_udp_trains_plans_and_evaluates(tmp_path, capsys):
    rec = tmp_path / "rec"
    _record(tmp_path, rec, 12, "train", 0)
    _record(tmp_path, rec, 3, "test", 1, script=True)
    ds = load_dataset(rec)
    assert len(ds.split("train")) == 12 and len(ds.split("test")) == 3 and ds.task_name == "scene"
    for d in ds:
        assert d.meta["source"] == "teleoperated" and float((d.tip - d.target).norm(dim=-1).max()) < 2e-3
    # the affine fit (ridge without penalty: the contexts are metre-scale)
    assert main(["fit", "--config", "eight/ridge", "--model.model.alpha", "0", "--data.data_dir", str(rec),
                 "--trainer.default_root_dir", str(tmp_path), "--trainer.logger.init_args.save_dir",
                 str(tmp_path / "runs"), "--trainer.enable_progress_bar", "false"]) == 0
    ck = sorted((tmp_path / "runs").rglob("last.ckpt"))[0]
    task = load_task("scene")
    k = ds.split("test")[0].context  # a held-out recording's context
    assert main(["plan", "--ckpt", str(ck), "--context", ",".join(map(str, k.tolist())),
                 "--out", str(tmp_path / "plan.json")]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    truth = _trace(task, k, 400)
    from tdcr_torch.tasks import resample_polyline

    gap = (torch.tensor(plan["executed"]) - resample_polyline(truth, 9)).norm(dim=-1).max()
    assert float(gap) < 3e-3, float(gap)  # the trace over a new nodule from 12 recordings: measured 0.8 mm
    assert main(["evaluate", "--ckpt", str(ck), "--data", str(rec), "--out", str(tmp_path / "eval.json")]) == 0
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["oracle_floor"] is None and "no ideal curve" in ev["note"] and ev["dense_frechet_to_ideal_m"] is None
    assert ev["n"] == 3 and 0 < ev["mean"] < 3e-3, ev["mean"]  # scored against the held-out recordings
    assert all(c["dense_frechet_m"] is None and c["score"] > 0 for c in ev["contexts"])
