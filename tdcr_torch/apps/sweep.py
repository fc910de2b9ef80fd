"""Hyperparameter grids (``tdcr sweep``), selected on the validation split only.

Grids (after the paper): ridge ``α ∈ {0.01, 0.1, 1, 10}``; kernel ridge
``α × γ ∈ {0.01, 0.1, 1, 10}²`` (the paper found γ = 10, α = 0.01); trajectory network
``2×16, 2×32, 2×64, 2×128, 3×32, 3×64, 3×128``. Each point is the task's shipped config
(``configs/<task>/<model>.yaml``) with the grid values overridden, fitted in the shared Lightning loop;
the score is the best ``val/frechet`` (m). Test demonstrations are never touched. Results go to a
CSV (rewritten atomically after every point, so an interrupted sweep keeps what it measured).
"""

from __future__ import annotations

import csv
import io
import itertools
import sys
import tempfile
from pathlib import Path

from tqdm.auto import tqdm

from ..utils.io import check_output_file, write_text_atomic
from .pipeline import model_config

__all__ = ["GRIDS", "run_sweep"]

_V = (0.01, 0.1, 1.0, 10.0)
GRIDS = {
    "ridge": [dict(alpha=a) for a in _V],
    "kernel_ridge": [dict(alpha=a, gamma=g) for a, g in itertools.product(_V, _V)],
    "mlp": [dict(depth=d, width=w) for d, w in ((2, 16), (2, 32), (2, 64), (2, 128), (3, 32), (3, 64), (3, 128))],
}


def run_sweep(data_dir: str | Path, models: list[str], out_csv: str | Path, epochs: int | None = None,
              progress: bool = True) -> list[dict]:
    unknown = [m for m in models if m not in GRIDS]
    if unknown:
        raise ValueError(f"--model: expected ridge, kernel_ridge, mlp or all, got {unknown}")
    from ..demos import load_dataset
    from ..training.cli import fit_and_test

    check_output_file(out_csv, "--out")
    task = load_dataset(data_dir).task_name
    points = [(m, hp) for m in models for hp in GRIDS[m]]
    rows: list[dict] = []
    bar = tqdm(points, desc="sweep", file=sys.stderr, disable=not progress)
    with tempfile.TemporaryDirectory() as runs:
        for i, (m, hp) in enumerate(bar):
            over = [a for k, v in hp.items() for a in (f"--model.model.init_args.{k}", str(v))]
            over += ["--model.validate_executed", "false"]
            if epochs is not None and m == "mlp":
                over += ["--trainer.max_epochs", str(int(epochs))]
            _, res = fit_and_test(model_config(task, m), data_dir, runs, f"{m}_{i}", test=False, overrides=over)
            rows.append({"model": m, **{k: hp.get(k, "") for k in ("alpha", "gamma", "depth", "width")},
                         "val_frechet_m": res["val/best_frechet"]})
            _write(out_csv, rows)
    for m in models:
        best = min((r for r in rows if r["model"] == m), key=lambda r: r["val_frechet_m"])
        best["selected"] = True
    _write(out_csv, rows)
    return rows


def _write(path, rows):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["model", "alpha", "gamma", "depth", "width", "val_frechet_m", "selected"])
    w.writeheader()
    for r in rows:
        w.writerow({**r, "selected": r.get("selected", False)})
    write_text_atomic(Path(path), buf.getvalue())
