#!/usr/bin/env python
"""Cost of training through the robot (issue 12 §4), as JSON.

    python scripts/bench_robot_training.py [--epochs 399] [--repeat 3] [--tasks eight pleural double_sphere]
                                           [--busy] [--out docs/bench/robot_training.json]

For each task: ``tdcr fit`` of ``configs/<task>/mlp.yaml`` (tip MSE only) and of
``configs/<task>/mlp_robot.yaml`` (plus L_config and L_exec through the implicit IK) on the
shipped ``data/<task>``, ``--epochs`` epochs, ``--repeat`` pairs of fits interleaved, each in
this process. An
epoch is timed from its training start to the next one's (training, validation, checkpoint: what
a user waits for); the executed-curve evaluation epoch is left out. Reported: the median epoch
of each (median over the repeats) and their ratio (the issue's target: ≤ 2× on the eight),
and the median training step alone. ``--busy`` repeats it with another process spinning on one core.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import tdcr_torch  # noqa: E402,F401  (before torch: its OpenMP wait policy, as the `tdcr` command runs)


def _fit(config: str, data: str, epochs: int) -> dict:
    import lightning.pytorch as pl

    from tdcr_torch.training.cli import quiet_lightning

    quiet_lightning()

    class Clock(pl.Callback):
        def __init__(self):
            self.starts, self.steps = [], []

        def on_train_epoch_start(self, trainer, module):
            self.starts.append(time.perf_counter())

        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self._t = time.perf_counter()

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            self.steps.append(time.perf_counter() - self._t)

    clock = Clock()
    from tdcr_torch.training import cli as tcli

    defaults = tcli._trainer_defaults
    tcli._trainer_defaults = lambda: {**defaults(), "callbacks": defaults()["callbacks"] + [clock]}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tcli.run_config(config, ["--data.data_dir", data, "--trainer.max_epochs", str(epochs + 1),
                                     "--trainer.logger.init_args.save_dir", tmp,
                                     "--trainer.enable_progress_bar", "false", "--model.executed_every_n_epochs", "0"])
    finally:
        tcli._trainer_defaults = defaults
    s = clock.starts
    epoch = [b - a for a, b in zip(s[1:-1], s[2:])]  # skip the first (warm-up) and the last (executed)
    return {"epoch_s": statistics.median(epoch), "step_s": statistics.median(clock.steps[1:]), "epochs": len(epoch)}


def measure(tasks, epochs: int, repeat: int) -> dict:
    out = {}
    for task in tasks:
        data = str(ROOT / "data" / task)
        runs = {"tip_mse": [], "robot": []}
        for _ in range(repeat):  # interleaved: host drift hits both alike
            runs["tip_mse"].append(_fit(f"{task}/mlp", data, epochs))
            runs["robot"].append(_fit(f"{task}/mlp_robot", data, epochs))
        med = {k: {m: statistics.median(r[m] for r in v) for m in ("epoch_s", "step_s")} for k, v in runs.items()}
        ratios = [b["epoch_s"] / a["epoch_s"] for a, b in zip(runs["tip_mse"], runs["robot"])]
        out[task] = {**med, "epoch_ratio": med["robot"]["epoch_s"] / med["tip_mse"]["epoch_s"],
                     "step_ratio": med["robot"]["step_s"] / med["tip_mse"]["step_s"],
                     "epoch_ratio_per_pair": ratios, "epochs_timed": runs["robot"][0]["epochs"], "repeat": repeat}
        print(f"{task}: epoch {1e3 * med['tip_mse']['epoch_s']:.1f} -> {1e3 * med['robot']['epoch_s']:.1f} ms "
              f"({out[task]['epoch_ratio']:.2f}x; pairs {', '.join(f'{r:.2f}' for r in ratios)}), step "
              f"{1e3 * med['tip_mse']['step_s']:.2f} -> {1e3 * med['robot']['step_s']:.2f} ms", file=sys.stderr)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=399, help="timed epochs (the configs' 400, less the last)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved fit pairs per task")
    ap.add_argument("--tasks", nargs="+", default=["eight", "double_sphere", "pleural"])
    ap.add_argument("--busy", action="store_true", help="also with another process spinning on one core")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"epochs": args.epochs, "repeat": args.repeat, "quiet": measure(args.tasks, args.epochs, args.repeat)}
    if args.busy:
        from bench_busy import one_core_busy

        with one_core_busy():
            res["one_core_busy"] = measure(args.tasks, args.epochs, args.repeat)
    from tdcr_torch.utils.io import write_json_atomic

    print(write_json_atomic(args.out, res) if args.out else json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
