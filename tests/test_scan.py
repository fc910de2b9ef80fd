"""The context read from a scan (issue 23 §3): the anatomy's scale and the spheres' radii and start
registered from partial, noisy scans; `tdcr context`; `tdcr plan --scan`."""

import json

import numpy as np
import pytest
import torch

from conftest import ROOT
from tdcr_torch.cli import main
from tdcr_torch.tasks import load_task
from tdcr_torch.tasks.scan import simulated_scan


def _g(seed):
    return torch.Generator().manual_seed(seed)


def test_anatomy_scale_from_partial_noisy_scans():
    """20 random scales in [0.5, 1.5], each scan 30 % of the scaled anatomy's surface with 0.5 mm
    noise per axis, in the robot frame: the scale within 2 % (measured: 0.1 %)."""
    task = load_task("pleural")
    g = _g(0)
    worst = 0.0
    for _ in range(20):
        s = 0.5 + float(torch.rand(1, generator=g, dtype=torch.float64))
        pts = simulated_scan(task.anatomy(s), 8000, 0.3, 5e-4, g)
        k, res = task.context_from_scan(pts)
        worst = max(worst, abs(float(k[3]) - s) / s)
        assert res < 1e-3, res  # the noise itself: ~0.4 mm over the nearest 90 %
        assert float(task.anatomy(float(k[3])).distance(k[None, :3])) < 1e-9  # p_ref on the fitted anatomy
    assert worst <= 0.02, worst


def test_double_sphere_radii_and_start_from_scans():
    """20 random contexts, a scan of the robot-facing 30 % of each sphere with 0.5 mm noise:
    radii within 0.5 mm (measured: 0.11 mm), the start within 1 mm."""
    task = load_task("double_sphere")
    g = _g(1)
    for k in task.sample_contexts(20, g):
        pts = simulated_scan(list(task.spheres(k)), 4000, 0.3, 5e-4, g, toward=task.patch.normal)
        kh, res = task.context_from_scan(pts)
        assert (kh[3:5] - k[3:5]).abs().max() <= 5e-4, (kh, k)
        assert float((kh[:3] - k[:3]).norm()) <= 1e-3 and res < 1e-3


def test_poor_fits_and_tasks_without_a_scan_are_refused():
    g = _g(2)
    ds = load_task("double_sphere")
    k = ds.sample_contexts(1, g)[0]
    lump = simulated_scan(load_task("pleural").anatomy(1.0), 3000, 0.3, 5e-4, g)  # not two spheres
    with pytest.raises(ValueError, match="--scan"):
        ds.context_from_scan(lump)
    spheres = simulated_scan(list(ds.spheres(k)), 3000, 0.3, 5e-4, g, toward=ds.patch.normal)
    with pytest.raises(ValueError, match="--scan: the anatomy does not fit"):
        load_task("pleural").context_from_scan(spheres)
    for name in ("eight", "ablation"):
        with pytest.raises(ValueError, match="--scan"):
            load_task(name).context_from_scan(spheres)


def _write_scan(path, pts_m, to_mm=True, transform=None):
    """Write points in mm in a scanner frame: ``transform`` (4x4) maps scanner to robot."""
    P = pts_m.numpy()
    if transform is not None:  # robot -> scanner: the inverse of the given rigid transform
        R, t = transform[:3, :3], transform[:3, 3]
        P = (P - t) @ R
    np.savetxt(path, P * (1000.0 if to_mm else 1.0))


def test_context_cli_units_frame_out_and_errors(tmp_path, capsys):
    from tdcr_torch.tasks.geometry import parse_transform

    task = load_task("pleural")
    g = _g(3)
    s = 1.23
    pts = simulated_scan(task.anatomy(s), 8000, 0.3, 5e-4, g)
    spec = "0.01 -0.02 0.03 0.1 -0.2 0.3"
    scan = tmp_path / "scan.xyz"
    _write_scan(scan, pts, transform=parse_transform(spec))
    out = tmp_path / "k.json"
    assert main(["context", "--task", "pleural", "--scan", str(scan), "--scan-scale", "0.001",
                 "--scan-transform", spec, "--out", str(out)]) == 0
    k = json.loads(out.read_text())
    assert k["task"] == "pleural" and k["fields"] == task.context_names and len(k["context"]) == 5
    assert abs(k["context"][3] - s) / s < 0.02 and k["residual_m"] < 1e-3
    capsys.readouterr()
    for argv, field in ((["--task", "pleural", "--scan", str(tmp_path / "none.xyz")], "--scan"),
                        (["--task", "eight", "--scan", str(scan), "--scan-scale", "0.001"], "--scan"),
                        (["--task", "pleural", "--scan", str(scan)], "--scan"),  # mm read as m: poor fit
                        (["--task", "pleural", "--scan", str(scan), "--scan-scale", "0.001", "--start", "1,2"],
                         "--start"),
                        (["--task", "pleural", "--scan", str(scan), "--scan-scale", "-1"], "--scan-scale"),
                        (["--task", "pleural", "--scan", str(scan), "--scan-transform", "1 2 x"], "--scan-transform"),
                        (["--task", "pleural", "--scan", str(scan), "--scan-transform", "1 2 3"], "--scan-transform")):
        assert main(["context", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and field in err[0], (argv, err)


@pytest.mark.skipif(not (ROOT / "checkpoints" / "pleural_mlp.ckpt").exists(), reason="shipped checkpoint absent")
def test_plan_from_a_scan_matches_the_plan_from_the_true_context(tmp_path, capsys):
    """`tdcr plan --scan`: the shipped anatomy network planned from a scan's κ and from the true κ;
    executed tips within 2 mm."""
    task = load_task("pleural")
    g = _g(4)
    k = task.sample_contexts(1, g)[0]
    scan = tmp_path / "scan.xyz"
    _write_scan(scan, simulated_scan(task.anatomy(float(k[3])), 8000, 0.3, 5e-4, g), to_mm=False)
    ck = str(ROOT / "checkpoints" / "pleural_mlp.ckpt")
    start = ",".join(map(str, k[:3].tolist()))
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["plan", "--ckpt", ck, "--scan", str(scan), "--start", start, "--no-motion", "--out", str(a)]) == 0
    assert main(["plan", "--ckpt", ck, "--context", ",".join(map(str, k.tolist())), "--no-motion",
                 "--out", str(b)]) == 0
    pa, pb = json.loads(a.read_text()), json.loads(b.read_text())
    diff = np.abs(np.array(pa["executed"]) - np.array(pb["executed"])).max()
    assert diff <= 2e-3, diff
    capsys.readouterr()
    assert main(["plan", "--ckpt", ck, "--scan", str(scan), "--context", "1,2,3"]) == 2
    assert "--scan" in capsys.readouterr().err
