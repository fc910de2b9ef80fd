"""Measures of the scripted demonstrator (issue: human-like demonstrations, continuous curves on
real anatomy). Prints JSON and writes ``docs/bench/demos.json``; ``scripts/readme_tables.py``
turns it into the README table.

    python scripts/demos_measures.py [--out docs/bench/demos.json] [--repeat 3]

1. **Affine residual.** 40 eight demonstrations (fresh contexts, seed 0) at ``level 0`` (style
   kept, no random variation): the RMS residual per keyframe (M = 9) of an ordinary least-squares
   affine fit in the context, for the protocol's persona mix and for each persona alone (and at
   level 1 for reference).
2. **Speed–curvature exponent** on the eight: fitted slope of log v on log κ per demonstration,
   mean ± std over 40 (mix, level 1 and level 0, and per persona at level 1).
3. **Continuity**: the largest step between consecutive samples over 30 pleural demonstrations
   (the protocol's 20 + 10 size) on the stand-in anatomy and, if ``../shared`` is present, on the
   real patient mesh.
4. **Frame invariance**: the same mesh written in millimetres in another frame and mapped back by
   ``mesh_scale 0.001`` + ``mesh_transform``: the largest difference of any recorded tip (6
   demonstrations per mesh).
5. **Protocol generation time** (median of ``--repeat``) for the three tasks.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tdcr_torch.demos import DemonstratorConfig, ScriptedDemonstrator, generate  # noqa: E402
from tdcr_torch.demos.analysis import affine_fit, max_step, speed_curvature_exponent  # noqa: E402
from tdcr_torch.tasks import TriangleMesh, load_task, parse_transform, resample_polyline  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "pleural_env_mesh.stl"
PERSONAS = ("careful", "average", "hasty")


def _eight(level: float, persona: str | None, n: int = 40):
    task = load_task("eight")
    k = task.sample_contexts(n, torch.Generator().manual_seed(0))
    cfg = DemonstratorConfig.from_dict(task.config.get("demonstrator"), "eight")
    from dataclasses import replace

    cfg = replace(cfg, level=level).with_persona(persona)
    recs = ScriptedDemonstrator(task, config=cfg).demonstrate(k, list(range(n)), progress=False)
    kf = torch.stack([resample_polyline(r.tip, task.protocol.keyframes) for r in recs])
    fit = affine_fit(k, kf)
    ex = np.array([speed_curvature_exponent(r.t, r.tip) for r in recs])
    return {"affine_rms_m": fit["rms_m"], "affine_explained": fit["explained"],
            "exponent_mean": float(ex.mean()), "exponent_std": float(ex.std()),
            "personas": sorted({r.persona for r in recs}), "n": n}


def _pleural(mesh=None, n: int = 30):
    task = load_task("pleural", mesh=str(mesh), start_point=None) if mesh else load_task("pleural")
    k = task.sample_contexts(n, torch.Generator().manual_seed(3))
    recs = ScriptedDemonstrator(task).demonstrate(k, list(range(n)), progress=False)
    steps = np.concatenate([torch.linalg.vector_norm(torch.diff(r.tip, dim=0), dim=-1).numpy() for r in recs])
    return {"max_step_m": max(max_step(r.tip) for r in recs), "median_step_m": float(np.median(steps)),
            "max_target_step_m": max(max_step(r.target) for r in recs),
            "max_ik_error_m": max(float(r.error.max()) for r in recs), "n": n}


def _invariance(mesh: TriangleMesh, n: int = 6):
    T = parse_transform([0.1, 0.2, -0.05, 0.3, 0.5, -1.2])
    Ti = np.linalg.inv(T)
    d = Path(tempfile.mkdtemp())
    a, b = d / "m.stl", d / "mm.stl"
    mesh.save(a)
    TriangleMesh((mesh.vertices.numpy() @ Ti[:3, :3].T + Ti[:3, 3]) * 1000.0, mesh.faces.numpy()).save(b)
    t1 = load_task("pleural", mesh=str(a), start_point=None)
    t2 = load_task("pleural", mesh=str(b), mesh_scale=0.001, mesh_transform=T.reshape(-1).tolist(), start_point=None)
    k1 = t1.sample_contexts(n, torch.Generator().manual_seed(3))
    k2 = t2.sample_contexts(n, torch.Generator().manual_seed(3))
    r1 = ScriptedDemonstrator(t1).demonstrate(k1, list(range(n)), progress=False)
    r2 = ScriptedDemonstrator(t2).demonstrate(k2, list(range(n)), progress=False)
    same = all(x.tip.shape == y.tip.shape for x, y in zip(r1, r2))
    return {"max_tip_difference_m": max(float((x.tip - y.tip).abs().max()) for x, y in zip(r1, r2)) if same else None,
            "same_lengths": same, "n": n}


def _protocol_time(name: str, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        out = Path(tempfile.mkdtemp()) / "d"
        t = time.perf_counter()
        generate(name, seed=0, out=out, protocol=True, progress=False)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench" / "demos.json"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    res = {"affine_level0": {}, "affine_level1": {}, "exponent_level1": {}}
    print("[measures] eight ...", file=sys.stderr)
    res["affine_level0"]["mix"] = _eight(0.0, None)
    res["affine_level1"]["mix"] = _eight(1.0, None)
    for p in PERSONAS + ("ideal",):
        res["affine_level0"][p] = _eight(0.0, p)
        if p != "ideal":
            res["exponent_level1"][p] = _eight(1.0, p)
    print("[measures] pleural continuity ...", file=sys.stderr)
    res["continuity"] = {"stand_in": _pleural()}
    from tdcr_torch.tasks.anatomy import default_pleural_mesh

    res["frame_invariance"] = {"stand_in": _invariance(default_pleural_mesh())}
    if REAL.exists():
        res["continuity"]["real_mesh"] = _pleural(REAL)
        res["frame_invariance"]["real_mesh"] = _invariance(TriangleMesh.from_file(REAL))
    print("[measures] protocol times ...", file=sys.stderr)
    res["protocol_seconds"] = {t: _protocol_time(t, args.repeat) for t in ("eight", "double_sphere", "pleural")}
    res["machine"] = {"torch_threads": torch.get_num_threads(), "repeat": args.repeat}
    write_json_atomic(args.out, res)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
