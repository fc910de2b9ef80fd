#!/usr/bin/env python
"""The two-segment benchmark robot (``rao2021_two_segment``) against the same robot with every
tendon ending at the tip (one segment, the same 81 nodes and collocation points), in one run:

* accuracy: fast path vs ``fk_ode`` at S = 161 over 100 random tension vectors (0–5 N), the
  largest node distance (m);
* throughput: FK of B = 4096 (float64, the default backend), interleaved, median of ``--repeat``, quiet and
  with another process keeping one core busy; the two-segment / one-segment time ratio;
* gradients: forward+backward (a linear functional of tip and tendon lengths) / forward, at
  B = 288 and 4096.

A multi-segment FK joins the segments' node arrays (rotations, positions, strains: one copy
each into a fresh allocation). On this host most of its extra time is the first touch of that
fresh memory, which glibc returns to the kernel after every call; ``allocator_kept`` re-runs
the throughput in a child process with glibc told to keep freed memory
(``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``), to separate that cost from the
computation.

    python scripts/bench_multisegment.py [--repeat 15] [--out docs/bench/multisegment.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_busy import one_core_busy  # noqa: E402
from bench_kinematics import _time  # noqa: E402
from tdcr_torch.robot import TendonRobot, load_robot, robot_from_dict  # noqa: E402
from tdcr_torch.robot.cosserat_ode import fk_ode  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402


def _robots() -> tuple[TendonRobot, TendonRobot]:
    two = TendonRobot("rao2021_two_segment")
    d = load_robot("rao2021_two_segment").to_dict()
    for t in d["tendons"]:
        t.pop("end", None)
    one = TendonRobot(robot_from_dict(d))
    return two, one


def _q(B: int, seed: int, hi: float = 5.0) -> torch.Tensor:
    return hi * torch.rand(B, 6, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _throughput(two: TendonRobot, one: TendonRobot, repeat: int) -> dict:
    """Interleaved (two, one, two, one, ...) so that the host's drift hits both; the ratio is
    the median of the per-pair ratios."""
    q = _q(4096, 1)
    two.fk(q), one.fk(q)
    ts = {"two_segment": [], "one_segment": []}
    for _ in range(repeat):
        for name, rob in (("two_segment", two), ("one_segment", one)):
            t = time.perf_counter()
            rob.fk(q)
            ts[name].append(time.perf_counter() - t)
    out = {name: {"ms": 1e3 * statistics.median(v), "fk_per_s": 4096 / statistics.median(v)} for name, v in ts.items()}
    out["ratio_two_over_one"] = statistics.median(a / b for a, b in zip(ts["two_segment"], ts["one_segment"]))
    return out


def _gradients(rob: TendonRobot, repeat: int) -> dict:
    out = {}
    for B in (288, 4096):
        q = _q(B, 2)
        w = torch.randn(B, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

        def fwd():
            with torch.no_grad():
                rob.fk(q)

        def fwd_bwd():
            qg = q.clone().requires_grad_(True)
            r = rob.fk(qg)
            ((r.tip * w).sum() + r.tendon_lengths.sum()).backward()

        f, fb = _time(fwd, repeat), _time(fwd_bwd, repeat)
        out[str(B)] = {"forward_ms": 1e3 * f, "forward_backward_ms": 1e3 * fb, "ratio": fb / f}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--out", default=None)
    ap.add_argument("--throughput-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    two, one = _robots()
    if args.throughput_only:
        print(json.dumps(_throughput(two, one, args.repeat)))
        return
    assert two.node_counts(81) == (41, 41) and one.n_colloc == two.n_colloc
    q = _q(100, 0)
    t = time.perf_counter()
    ode = fk_ode(two, q, n_nodes=161)
    ode_s = time.perf_counter() - t
    fast = two.fk(q, n_nodes=161)
    out = {
        "robot": "rao2021_two_segment", "backend": two.backend.name, "nodes": 81, "n_colloc": two.n_colloc,
        "threads": torch.get_num_threads(),
        "accuracy": {"configs": 100, "tension_range_N": [0, 5], "nodes": 161,
                     "max_node_error_m": float((fast.positions - ode["positions"]).norm(dim=-1).max()),
                     "max_tip_error_m": float((fast.tip - ode["tip"]).norm(dim=-1).max()),
                     "fk_ode_seconds": ode_s},
        "throughput_B4096": {"quiet": _throughput(two, one, args.repeat)},
        "gradients_two_segment": _gradients(two, args.repeat),
        "gradients_one_segment": _gradients(one, args.repeat),
    }
    with one_core_busy():
        out["throughput_B4096"]["busy"] = _throughput(two, one, args.repeat)
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_=str(1 << 30), MALLOC_TRIM_THRESHOLD_=str(1 << 30))
    child = subprocess.run([sys.executable, __file__, "--throughput-only", "--repeat", str(args.repeat)], env=env,
                           capture_output=True, text=True, check=True)
    out["throughput_B4096"]["allocator_kept"] = json.loads(child.stdout.strip().splitlines()[-1])
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
