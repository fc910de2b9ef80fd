"""Dataset summaries: numbers (JSON) and a figure (``tdcr demos show``)."""

from __future__ import annotations

import sys

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos.dataset import load_dataset
from ..demos.reference import reference_curve, spread_to_ideal
from ..robot import TendonRobot
from ..tasks import load_task, task_from_dict
from ..evaluation.plots import plot_demos

__all__ = ["dataset_summary", "task_of"]


def task_of(ds):
    """Rebuild the task a dataset was recorded for (from its saved config)."""
    cfg = ds.header["task"].get("config") or {"task": ds.task_name}
    try:
        return task_from_dict(cfg, str(ds.root / "dataset.json"))
    except ValueError:
        return load_task(ds.task_name)


def _stats(x) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def dataset_summary(root: str | Path, png: str | Path | None = None, max_panels: int = 3) -> dict[str, Any]:
    """Summary of a dataset and (``png`` or ``DIR/demos.png``) a figure. Spread numbers: Fréchet
    distance of each demonstration to its ideal curve, and for the eight the paper's
    reference-curve scores (reference frame)."""
    ds = load_dataset(root)
    if len(ds) == 0:
        raise ValueError(f"{root}: the dataset holds no demonstrations")
    task = task_of(ds)
    robot = TendonRobot(ds.robot_spec())
    out: dict[str, Any] = {"dir": str(ds.root), "task": ds.task_name, "robot": ds.header["robot"]["name"],
                           "format_version": ds.header["version"], "n": len(ds),
                           "splits": {s: len(ds.split(s)) for s in ("train", "val", "test") if ds.split(s)},
                           "samples": _stats([len(d.t) for d in ds]), "duration_s": _stats([float(d.t[-1]) for d in ds]),
                           "max_ik_error_m": float(max(float((d.tip - d.target).norm(dim=-1).max()) for d in ds)),
                           "sources": sorted({d.meta.get("source", "?") for d in ds})}
    tips = [d.tip for d in ds]
    ctx = ds.contexts()
    out["frechet_to_ideal_m"] = _stats(spread_to_ideal(task, ctx, tips).numpy())
    if ds.task_name == "eight":
        for split in ("train", "test"):
            sel = ds.split(split)
            if len(sel) >= 2:
                ref = reference_curve(task, torch.stack([d.context for d in sel]), [d.tip for d in sel])
                out[f"reference_frechet_{split}_m"] = {"mean": ref.mean, "std": ref.std}
    fig = Path(png) if png else ds.root / "demos.png"
    from ..utils.io import OutputError

    try:
        out["png"] = str(plot_demos(task, ds.demos, robot, fig, max_panels=max_panels))
    except OutputError as e:  # e.g. a read-only dataset: the summary is still printed
        out["png"] = None
        print(f"tdcr: warning: figure skipped: {e}", file=sys.stderr)
    return out
