#!/usr/bin/env python
"""The teleoperation recorder's IK rate, as JSON (issue 13: >= 30 Hz on this 2-core CPU).

    python scripts/bench_teleop.py [--ticks 300] [--out docs/bench/teleop.json]

For each task (the eight and the double sphere on paper_plane, the anatomy on paper_pleural): a
headless TeleopSession whose handle moves along the context's ideal curve, one tick per point
(the warm-started IK solve the app runs every frame), as a hand on the device would at 30 Hz.
Reported: the median tick time and its rate, the 95th-percentile tick, and the largest tracking
error (tip to handle) while following.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tdcr_torch.tasks import load_task  # noqa: E402
from tdcr_torch.teleop.session import TeleopSession  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"ticks": args.ticks, "tasks": {}}
    for name in ("eight", "double_sphere", "pleural"):
        task = load_task(name)
        with tempfile.TemporaryDirectory() as d:
            s = TeleopSession(task, Path(d) / "rec", n=1)
            curve = s.ideal_curve(args.ticks)  # ~10 s of drawing at 30 Hz
            ts, err = [], []
            for p in curve:
                s.set_handle(p)
                t = time.perf_counter()
                s.tick()
                ts.append(time.perf_counter() - t)
                err.append(s.state.tracking_error_m)
        ts = sorted(ts[5:])
        med = statistics.median(ts)
        res["tasks"][name] = {"robot": s.robot.spec.name, "median_tick_ms": 1e3 * med, "rate_hz": 1 / med,
                              "p95_tick_ms": 1e3 * ts[int(0.95 * len(ts))], "max_tracking_error_m": max(err[5:])}
        print(f"{name}: {1 / med:.0f} Hz (median tick {1e3 * med:.2f} ms, p95 {1e3 * ts[int(0.95 * len(ts))]:.2f} ms), "
              f"tracking <= {1e3 * max(err[5:]):.3f} mm", file=sys.stderr)
    print(write_json_atomic(args.out, res) if args.out else res)


if __name__ == "__main__":
    main()
