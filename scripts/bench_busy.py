#!/usr/bin/env python
"""Slowdown on a shared machine: a workload timed alone and while another process keeps one
core busy (a spinning Python loop), median of ``--repeat`` runs each, as JSON.

    python scripts/bench_busy.py [--repeat 3] [--out docs/bench/busy.json]

Workloads: ``demos``: ``tdcr demos generate --task eight --n 10`` (small batches: the demonstrator
tracks 10 targets per IK step); ``ik1``: 200 single-target cold IK solves; ``fk4096``: FK of 4096
configurations (large batches, where both cores pay off). Each runs in a fresh subprocess that
imports tdcr_torch before torch (so the package's ``OMP_WAIT_POLICY=PASSIVE`` default applies, as
in the ``tdcr`` command).
The issue's target: <= 1.6x slowdown with one core taken.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WORKLOADS = {
    "demos": "from tdcr_torch.demos import generate; import tempfile; "
             "generate('eight', n=10, seed=0, out=tempfile.mkdtemp() + '/d', progress=False)",
    "ik1": "import tdcr_torch, torch; from tdcr_torch.robot import TendonRobot; from tdcr_torch.robot.ik import solve_ik; "
           "r = TendonRobot('paper_plane'); g = torch.Generator().manual_seed(0); "
           "q = r.q_lower + (r.q_upper - r.q_lower) * torch.rand(200, r.n_q, generator=g, dtype=r.dtype); "
           "x = r.fk(q).tip; solve_ik(r, x[0]); import time; t = time.perf_counter(); "
           "[solve_ik(r, x[i]) for i in range(200)]; print('T', time.perf_counter() - t)",
    "fk4096": "import tdcr_torch, torch; from tdcr_torch.robot import TendonRobot; r = TendonRobot('paper_plane'); "
              "g = torch.Generator().manual_seed(0); "
              "q = r.q_lower + (r.q_upper - r.q_lower) * torch.rand(4096, r.n_q, generator=g, dtype=r.dtype); "
              "r.fk(q); import time; t = time.perf_counter(); [r.fk(q) for _ in range(10)]; "
              "print('T', time.perf_counter() - t)",
}


def _spin(stop):
    x = 0
    while not stop.is_set():
        x += 1


@contextlib.contextmanager
def one_core_busy():
    """Another process spinning on one core for the duration of the block (the other scripts'
    ``--busy`` measurements use this too)."""
    stop = mp.Event()
    p = mp.Process(target=_spin, args=(stop,))
    p.start()
    time.sleep(0.3)
    try:
        yield
    finally:
        stop.set()
        p.join()


def _run(code: str) -> float:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(r.stderr)
    inner = [ln for ln in r.stdout.splitlines() if ln.startswith("T ")]
    return float(inner[-1].split()[1]) if inner else wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workloads", nargs="+", default=list(WORKLOADS))
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"cpu_count": os.cpu_count(), "repeat": args.repeat, "workloads": {}}
    for name in args.workloads:
        alone, busy = [], []
        for _ in range(args.repeat):  # interleaved, so host drift hits both alike
            alone.append(_run(WORKLOADS[name]))
            stop = mp.Event()
            p = mp.Process(target=_spin, args=(stop,))
            p.start()
            time.sleep(0.3)
            try:
                busy.append(_run(WORKLOADS[name]))
            finally:
                stop.set()
                p.join()
        a, b = statistics.median(alone), statistics.median(busy)
        res["workloads"][name] = {"alone_s": a, "busy_s": b, "slowdown": b / a, "alone_runs": alone,
                                  "busy_runs": busy}
        print(f"{name}: alone {a:.2f} s, one core busy {b:.2f} s, slowdown {b / a:.2f}x", file=sys.stderr)
    sys.path.insert(0, str(ROOT))
    from tdcr_torch.utils.io import write_json_atomic

    print(write_json_atomic(args.out, res) if args.out else json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
