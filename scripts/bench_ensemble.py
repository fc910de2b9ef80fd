#!/usr/bin/env python
"""The experiments' stacked training (``training/loop.train_ensemble``) against one network at a
time (``train_network``), in one run: seconds per Adam step of the authors' 2×128 network (batch
32 of 50 demonstrations, float32, one thread), alone and per network of a stack of ten; median of
``--repeat``, quiet and with another process keeping one core busy.

    python scripts/bench_ensemble.py [--repeat 3] [--out docs/bench/ensemble.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_busy import one_core_busy  # noqa: E402
from tdcr_torch.models import TrajectoryNetwork  # noqa: E402
from tdcr_torch.training.loop import train_ensemble, train_network  # noqa: E402
from tdcr_torch.utils.io import write_json_atomic  # noqa: E402

E, N, EPOCHS, BATCH = 10, 50, 150, 32
STEPS = EPOCHS * -(-N // BATCH)


def _measure(repeat: int) -> dict:
    g = torch.Generator().manual_seed(0)
    K = torch.rand(E, N, 6, generator=g)
    T = torch.rand(E, N, 9, 3, generator=g)
    alone, stacked = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        train_network(TrajectoryNetwork(6, 9, 2, 128), K[0], T[0], lr=0.01, epochs=EPOCHS, batch_size=BATCH)
        alone.append((time.perf_counter() - t) / STEPS)
        t = time.perf_counter()
        train_ensemble([TrajectoryNetwork(6, 9, 2, 128) for _ in range(E)], K, T, lr=0.01, epochs=EPOCHS,
                       batch_size=BATCH, seeds=list(range(E)))
        stacked.append((time.perf_counter() - t) / STEPS / E)
    a, s = statistics.median(alone), statistics.median(stacked)
    return {"alone_ms_per_step": 1e3 * a, "stacked_ms_per_network_step": 1e3 * s, "ratio": a / s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    _measure(1)  # warm-up
    out = {"networks_stacked": E, "arch": "2x128", "batch": BATCH, "quiet": _measure(args.repeat)}
    with one_core_busy():
        out["busy"] = _measure(args.repeat)
    print(json.dumps(out, indent=2))
    if args.out:
        write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()
