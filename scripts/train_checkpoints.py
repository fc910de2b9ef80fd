#!/usr/bin/env python
"""Make the shipped checkpoints: for each task, the paper protocol of scripted demonstrations
(seed 0), the three models fitted from their shipped configs (``configs/<task>/<model>.yaml``) in the
one Lightning loop, tested on the fresh test contexts.
Writes ``checkpoints/<task>_<model>.ckpt``, ``checkpoints/metrics.json`` and
``checkpoints/README.md`` (measured table).

    python scripts/train_checkpoints.py [--tasks eight double_sphere pleural] [--data data]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tdcr_torch.apps.pipeline import MODELS, model_config  # noqa: E402
from tdcr_torch.demos import generate, load_dataset  # noqa: E402
from tdcr_torch.training.cli import fit_and_test  # noqa: E402
from tdcr_torch.utils.io import write_bytes_atomic, write_json_atomic, write_text_atomic  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["eight", "double_sphere", "pleural"])
    ap.add_argument("--data", default=str(ROOT / "data"))
    ap.add_argument("--out", default=str(ROOT / "checkpoints"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    mpath = out / "metrics.json"
    metrics = json.loads(mpath.read_text()) if mpath.exists() else {}
    with tempfile.TemporaryDirectory() as runs:
        for task in args.tasks:
            data = Path(args.data) / task
            t = time.perf_counter()
            if not (data / "dataset.json").exists() or len(load_dataset(data)) == 0:
                generate(task, seed=0, out=data, protocol=True)
            gen_s = time.perf_counter() - t
            for name in MODELS:
                t = time.perf_counter()
                ck, m = fit_and_test(model_config(task, name), data, runs, f"{task}_{name}", seed=0)
                dst = out / f"{task}_{name}.ckpt"
                write_bytes_atomic(dst, ck.read_bytes())
                metrics[f"{task}_{name}"] = {**m, "fit_and_test_s": time.perf_counter() - t,
                                             "demonstrations_s": gen_s, "checkpoint": dst.name}
                print(f"{task} {name}: {m}", flush=True)
                write_json_atomic(mpath, metrics)
    lines = ["# Shipped checkpoints", "",
             "Made by `python scripts/train_checkpoints.py` from scripted demonstrations (paper protocols, seed 0).",
             "Test metrics on the fresh test contexts (discrete Fréchet of the M waypoints vs the demonstrated",
             "keyframes, mean over the test demonstrations; executed = after IK on the robot):", "",
             "| checkpoint | test Fréchet predicted (m) | test Fréchet executed (m) | max IK error (m) |", "|---|---|---|---|"]
    for k, m in sorted(metrics.items()):
        lines.append(f"| `{m['checkpoint']}` | {m['test/frechet']:.4f} | {m['test/executed_frechet']:.4f} | "
                     f"{m['test/ik_error']:.1e} |")
    lines += ["", "Use: `tdcr plan --ckpt checkpoints/eight_mlp.ckpt --context 0.094,0,0.125,0.02,0.03,1 --out plan.json`."]
    write_text_atomic(out / "README.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
