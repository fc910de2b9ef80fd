#!/usr/bin/env python
"""Time ``Planner.plan`` (the waypoints and the continuous motion between them) per context; JSON.

    python scripts/bench_plan.py [--contexts 4] [--repeat 3] [--tasks eight,double_sphere,pleural]
                                 [--out docs/bench/plan.json]

On the shipped ``checkpoints/<task>_mlp.ckpt``, ``--contexts`` contexts sampled from the task
(seed 1) after one warm-up plan, in this process: each context planned ``--repeat`` times, its
time the median of those (a plan the OS descheduled once does not read as slow), then over the
contexts the median and the largest, and the motion's steps. The issue's target: <= 0.5 s per
plan.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import tdcr_torch  # noqa: E402,F401  (before torch, as the `tdcr` command)
import torch  # noqa: E402
from tdcr_torch.planning import load_planner  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402

TASKS = ("eight", "double_sphere", "pleural")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--contexts", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tasks = args.tasks.split(",")
    if args.contexts < 1:
        ap.error("--contexts: must be >= 1")
    if args.repeat < 1:
        ap.error("--repeat: must be >= 1")
    if any(t not in TASKS for t in tasks):
        ap.error(f"--tasks: choose from {', '.join(TASKS)}")
    out = {}
    for task in tasks:
        pl = load_planner(ROOT / "checkpoints" / f"{task}_mlp.ckpt")
        kappa = pl.task_model().sample_contexts(args.contexts, torch.Generator().manual_seed(1))
        pl.plan(kappa[0])  # warm-up: kernels, plans, seed tables
        ts, steps = [], []
        for k in kappa:
            rep = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                p = pl.plan(k)
                rep.append(time.perf_counter() - t)
            ts.append(statistics.median(rep))
            steps.append(None if p.motion is None else int(p.motion.q.shape[0]))
        out[task] = {"plan_s_median": statistics.median(ts), "plan_s_max": max(ts), "plan_s": ts,
                     "repeat": args.repeat, "motion_steps": steps}
        print(f"{task}: {statistics.median(ts):.3f} s median", file=sys.stderr)
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
