#!/usr/bin/env python
"""Play a path into a running ``tdcr teleop`` through its UDP device protocol.

    python scripts/teleop_send.py --demo data/eight/demos/000003.npz [--port 9870] [--rate 30]
    python scripts/teleop_send.py --task eight --context 0.094,0,0.125,0.03,0.03,1 [--points 150]
    python scripts/teleop_send.py --csv path.csv          # x,y,z per line (m, robot base frame)

Sends the first point, waits for the robot to get there, presses ``record``, streams the points
as ``position`` datagrams (``--rate`` per second, converted to device coordinates by the inverse
of ``--map-scale``/``--map-offset``, as a device driver would), then ``stop``. ``--no-record``
only streams. ``--garbage K`` adds a malformed datagram after every K-th point (the recorder
ignores and counts them). A demonstration's own timing is not kept: the path is resampled to
``--points`` points when given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tdcr_torch.teleop.protocol import Mapping, play  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--demo", help="a demonstration file (.npz of a tdcr-demos dataset): its tip path")
    src.add_argument("--task", help="a task: its ideal curve for --context")
    src.add_argument("--csv", help="x,y,z per line (m, robot base frame)")
    ap.add_argument("--context", help="with --task: the context, comma-separated")
    ap.add_argument("--points", type=int, default=None, help="resample the path to this many points (arc length)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=9870)
    ap.add_argument("--rate", type=float, default=30.0, help="datagrams per second (default 30)")
    ap.add_argument("--map-scale", type=float, default=1.0)
    ap.add_argument("--map-offset", default="0,0,0")
    ap.add_argument("--no-record", action="store_true", help="only stream (no record / stop buttons)")
    ap.add_argument("--garbage", type=int, default=0, help="a malformed datagram after every K-th point")
    args = ap.parse_args()
    try:
        import torch

        from tdcr_torch.tasks import load_task
        from tdcr_torch.tasks.base import resample_polyline

        if args.demo:
            with np.load(args.demo, allow_pickle=False) as z:
                pts = torch.as_tensor(z["tip"], dtype=torch.float64)
        elif args.task:
            if not args.context:
                raise ValueError("--context: needed with --task")
            task = load_task(args.task)
            k = task.check_context(torch.tensor([float(v) for v in args.context.split(",")], dtype=torch.float64))
            pts = task.ideal_curve(k, args.points or 150)
        else:
            pts = torch.as_tensor(np.loadtxt(args.csv, delimiter=",", ndmin=2), dtype=torch.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise ValueError(f"path: expected at least 2 points of x,y,z, got shape {tuple(pts.shape)}")
        if args.points:
            pts = resample_polyline(pts, args.points)
        offset = tuple(float(v) for v in args.map_offset.split(","))
        n = play(pts.tolist(), args.host, args.port, args.rate, Mapping(args.map_scale, offset),
                 record=not args.no_record, garbage_every=args.garbage)
    except (ValueError, OSError, KeyError) as e:
        print(f"teleop_send: error: {e}", file=sys.stderr)
        return 2
    print(f"teleop_send: {n} datagrams to {args.host}:{args.port}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
