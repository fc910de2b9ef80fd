"""Dataset summaries: numbers (JSON) and a figure (``tdcr demos show``)."""

from __future__ import annotations

import sys

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos.dataset import load_dataset
from ..evaluation.metrics import spread_to_ideal
from ..robot import TendonRobot
from ..demos.analysis import affine_fit, max_step, speed_curvature_exponent
from ..evaluation.plots import plot_demos, plot_personas

__all__ = ["dataset_summary", "persona_summary"]


def _stats(x) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}


def dataset_summary(root: str | Path, png: str | Path | None = None, max_panels: int = 3) -> dict[str, Any]:
    """Summary of a dataset and (``png`` or ``DIR/demos.png``) a figure. Spread numbers: Fréchet
    distance of each demonstration to its ideal curve, and for the eight the paper's
    reference-curve scores (reference frame) where the task's metric has one
    (:meth:`~tdcr_torch.evaluation.metrics.Metric.reference_spread`)."""
    ds = load_dataset(root)
    if len(ds) == 0:
        raise ValueError(f"{root}: the dataset holds no demonstrations")
    task = ds.task()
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
    metric = task.metric()
    for split in ("train", "test"):
        sel = ds.split(split)
        if len(sel) >= 2:
            ref = metric.reference_spread(torch.stack([d.context for d in sel]), [d.tip for d in sel])
            if ref is not None:
                out[f"reference_frechet_{split}_m"] = {"mean": ref.mean, "std": ref.std}
    out["personas"] = persona_summary(task, ds.demos)
    fig = Path(png) if png else ds.root / "demos.png"
    from ..utils.io import OutputError

    try:
        out["png"] = str(plot_demos(task, ds.demos, robot, fig, max_panels=max_panels))
        out["personas_png"] = str(plot_personas(task, ds.demos, fig.with_name(fig.stem + "_personas.png")))
    except OutputError as e:  # e.g. a read-only dataset: the summary is still printed
        out["png"] = out["personas_png"] = None
        print(f"tdcr: warning: figure skipped: {e}", file=sys.stderr)
    return out


def persona_summary(task, demos) -> dict[str, Any]:
    """Per persona (``meta["persona"]``; ``"all"`` for every demonstration): the count, the
    Fréchet spread to the ideal curve (m), the share of the keyframes' variance an affine fit in
    the context explains and its RMS residual (m; needs more demonstrations than context
    entries), the largest step between samples (m) and the fitted speed-curvature exponent
    (mean and std over demonstrations; the two-thirds power law predicts -1/3)."""
    groups: dict[str, list] = {"all": list(demos)}
    for d in demos:
        groups.setdefault(d.meta.get("persona", "unknown"), []).append(d)
    M = task.protocol.keyframes
    out = {}
    for name, ds in groups.items():
        ctx = torch.stack([d.context for d in ds])
        row: dict[str, Any] = {"n": len(ds),
                               "frechet_to_ideal_m": _stats(spread_to_ideal(task, ctx, [d.tip for d in ds]).numpy()),
                               "max_step_m": max(max_step(d.tip) for d in ds)}
        if len(ds) > ctx.shape[1] + 1:
            fit = affine_fit(ctx, torch.stack([d.keyframes(M) for d in ds]))
            row["affine_explained"] = fit["explained"]
            row["affine_rms_m"] = fit["rms_m"]
        else:
            row["affine_explained"] = row["affine_rms_m"] = None
        ex = []
        for d in ds:
            try:
                ex.append(speed_curvature_exponent(d.t, d.tip))
            except ValueError:
                pass
        row["speed_exponent"] = _stats(ex) if ex else None
        out[name] = row
    return out
