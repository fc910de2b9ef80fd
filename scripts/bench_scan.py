#!/usr/bin/env python
"""The context read from a scan (issue 23 §3), measured: 20 random cases per task, each scan 30 %
of the environment's surface with 0.5 mm Gaussian noise per axis
(:func:`tdcr_torch.tasks.scan.simulated_scan`), in the robot frame: the pleural anatomy's scale
``s ~ U(0.5, 1.5)`` (relative error), the double sphere's radii (absolute error) and start; the
time per scan (read κ from the points; median and maximum), quiet and with another process
keeping one core busy.

    python scripts/bench_scan.py [--out docs/bench/scan.json]

Targets: |ŝ − s| ≤ 2 % of s, radii within 0.5 mm, ≤ 5 s per scan.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_busy import one_core_busy  # noqa: E402
from tdcr_torch.tasks import load_task  # noqa: E402
from tdcr_torch.tasks.scan import simulated_scan  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402


def _cases(n: int = 20):
    g = torch.Generator().manual_seed(0)
    pl, ds = load_task("pleural"), load_task("double_sphere")
    out = []
    for _ in range(n):
        s = 0.5 + float(torch.rand(1, generator=g, dtype=torch.float64))
        out.append(("pleural", pl, s, simulated_scan(pl.anatomy(s), 8000, 0.3, 5e-4, g)))
    for k in ds.sample_contexts(n, g):
        out.append(("double_sphere", ds, k, simulated_scan(list(ds.spheres(k)), 4000, 0.3, 5e-4, g,
                                                           toward=ds.patch.normal)))
    return out


def _run(cases) -> dict:
    res: dict = {"pleural": {"rel_error": [], "s": [], "seconds": []},
                 "double_sphere": {"radius_error_m": [], "start_error_m": [], "seconds": []}}
    for name, task, truth, pts in cases:
        t = time.perf_counter()
        k, _ = task.context_from_scan(pts)
        dt = time.perf_counter() - t
        r = res[name]
        r["seconds"].append(dt)
        if name == "pleural":
            r["rel_error"].append(abs(float(k[3]) - truth) / truth)
            r["s"].append(truth)
        else:
            r["radius_error_m"].append(float((k[3:5] - truth[3:5]).abs().max()))
            r["start_error_m"].append(float((k[:3] - truth[:3]).norm()))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cases = _cases()
    _run(cases[:2])  # warm-up: the C kernels built and loaded
    quiet = _run(cases)
    with one_core_busy():
        busy = _run(cases)
    out = {"cases_per_task": len(cases) // 2, "coverage": 0.3, "noise_m_per_axis": 5e-4,
           "torch_threads": torch.get_num_threads(),
           "pleural": {"max_rel_scale_error": max(quiet["pleural"]["rel_error"]),
                       "median_s": float(np.median(quiet["pleural"]["seconds"])),
                       "max_s": max(quiet["pleural"]["seconds"]),
                       "busy_median_s": float(np.median(busy["pleural"]["seconds"])),
                       "busy_max_s": max(busy["pleural"]["seconds"])},
           "double_sphere": {"max_radius_error_m": max(quiet["double_sphere"]["radius_error_m"]),
                             "max_start_error_m": max(quiet["double_sphere"]["start_error_m"]),
                             "median_s": float(np.median(quiet["double_sphere"]["seconds"])),
                             "max_s": max(quiet["double_sphere"]["seconds"]),
                             "busy_max_s": max(busy["double_sphere"]["seconds"])},
           "targets": {"rel_scale_error": 0.02, "radius_error_m": 5e-4, "seconds": 5.0}}
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
