#!/usr/bin/env python
"""One thread or two for the one-call FK at mid-size batches, quiet and with the other core busy, as JSON.

    python scripts/bench_fk_threads.py [--rounds 60] [--out docs/bench/fk_threads.json]

For each paper robot and B = 32, 64, 144 (two, four and nine of the kernel's blocks of 16
configurations; 144 is the eight's training batch of 16 contexts x 9 waypoints), the one-call FK
with the tip Jacobian (what every LM iteration of the IK runs) on one thread and on two, the two
alternating ``--rounds`` times; the median and the 90th percentile of each, and the ratio of the
medians (two threads / one). Then the same with another process spinning on one core
(``bench_busy.one_core_busy``). It is what ``CBackend.fk_threads`` is chosen from: every thread
from two blocks on.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import tdcr_torch  # noqa: E402,F401  (before torch: the package's OpenMP wait policy)
import torch  # noqa: E402
from bench_busy import one_core_busy  # noqa: E402
from tdcr_torch.robot import TendonRobot  # noqa: E402
from tdcr_torch.robot._fused import native  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402

BATCHES = (32, 64, 144)


def _measure(robot: TendonRobot, B: int, rounds: int) -> dict:
    g = torch.Generator().manual_seed(B)
    u = torch.rand(B, robot.n_q, generator=g, dtype=torch.float64).to(robot.dtype)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * (0.05 + 0.9 * u)
    S = robot.spec.backbone.n_nodes
    layout, consts, _, _ = robot._fused_plan(S, robot.n_colloc)
    times = {1: [], 2: []}
    for _ in range(rounds):
        for nt in (1, 2):
            t = time.perf_counter()
            native.fk_forward(q, layout, consts, robot.n_tendons, S, robot.spec.insertion, 1e-12, 30, nt, True)
            times[nt].append(time.perf_counter() - t)
    med = {nt: statistics.median(v) * 1e3 for nt, v in times.items()}
    p90 = {nt: sorted(v)[int(0.9 * len(v))] * 1e3 for nt, v in times.items()}
    return {"points": B * (2 * S - 1), "one_thread_ms": med[1], "two_threads_ms": med[2],
            "one_thread_p90_ms": p90[1], "two_threads_p90_ms": p90[2], "two_over_one": med[2] / med[1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=60)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds: must be >= 1")
    if torch.get_num_threads() < 2:
        ap.error("needs two threads (torch.get_num_threads() is 1)")
    robots = [TendonRobot(n) for n in ("paper_plane", "paper_pleural")]
    out = {"machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count()},
           "rounds": args.rounds, "quiet": {}, "one_core_busy": {}}
    for r in robots:
        out["quiet"][r.spec.name] = {str(B): _measure(r, B, args.rounds) for B in BATCHES}
    with one_core_busy():
        for r in robots:
            out["one_core_busy"][r.spec.name] = {str(B): _measure(r, B, args.rounds) for B in BATCHES}
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
