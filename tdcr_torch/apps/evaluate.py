"""``tdcr evaluate``: a checkpoint scored on a dataset split by the paper's metric, the authors'
way (:mod:`tdcr_torch.evaluation.metrics`), with the human band or the oracle floor and this
project's dense-curve metrics beside it."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos.dataset import load_dataset
from ..evaluation.metrics import dense_execution, execute_from_rest, motion_metrics
from ..planning import load_planner
from ..utils.io import check_output_file, write_json_atomic

__all__ = ["evaluate"]


def _ms(x) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def evaluate(ckpt: str | Path, data: str | Path, out: str | Path, split: str = "test", tol: float = 1e-5,
             restarts: int = 4) -> dict[str, Any]:
    """Score ``ckpt`` on the ``split`` demonstrations of the dataset ``data``; write the full
    result (per context: context, waypoints, configurations, executed tips, score) to ``out``
    (JSON, SI units, atomically) and return it.

    The metric is the task's (:meth:`~tdcr_torch.tasks.base.Task.metric`): for the eight the
    reference-displacement Fréchet (``eight_reference_frechet``, in the reference frame) with the
    human band, for the other tasks the Fréchet distance of the executed tips to the held-out
    demonstration's keyframes (``keyframe_frechet``, robot frame) with the oracle floor. Each waypoint is
    solved from the previous solution (the first from rest); where that misses ``tol``, from up
    to ``restarts`` random starts: the authors' solver reached its waypoints, while a single local
    solve of this one from rest stalls at the zero-tension bound for about half the eights
    (``restarts=0`` shows it). The waypoints are then executed as one continuous motion from the
    first one's configuration (:func:`~tdcr_torch.planning.motion.execute_motion`, the body kept
    out of the task's tissue), and :func:`~tdcr_torch.evaluation.metrics.motion_metrics` scores
    it (``motion`` in the summary, the same names and the ``trajectory`` per context)."""
    check_output_file(out, "--out")
    if split not in ("train", "val", "test"):
        raise ValueError(f"--split: expected train, val or test, got {split!r}")
    planner = load_planner(ckpt)
    ds = load_dataset(data)
    if ds.task_name != planner.task:
        raise ValueError(f"--data: {data} holds task {ds.task_name!r}, the checkpoint is for {planner.task!r}")
    task = ds.task()
    demos = ds.split(split)
    if not demos:
        raise ValueError(f"--split: {data} has no {split!r} demonstrations")
    M = planner.model.n_waypoints
    t0 = time.perf_counter()
    ctx = torch.stack([d.context for d in demos])
    K = torch.stack([d.keyframes(M) for d in demos])
    W = planner.predict(ctx)
    q, E, err = execute_from_rest(planner.robot, W, tol=tol, restarts=restarts)
    res: dict[str, Any] = {"task": task.name, "model": planner.kind, "ckpt": str(ckpt), "data": str(data),
                           "split": split, "n_waypoints": M, "ik_tol_m": tol, "ik_restarts": restarts}
    train = ds.split("train")
    metric = task.metric(torch.stack([d.context for d in train]) if train else None,
                         torch.stack([d.keyframes(M) for d in train]) if train else None)
    if metric.needs_training and not train:
        raise ValueError(f"--data: {data} has no training demonstrations for the {metric.name} metric")
    scores = metric(ctx, E, K)
    res["metric"] = metric.name
    res.update(metric.describe())
    band = metric.human_band(ctx, K)
    if band is not None:
        res["human_band"] = {"train": _ms(band["train"]), f"held_out_{split}": _ms(band["held_out"])}
    oracle = metric.oracle_floor(ctx, K)
    if oracle is not None:
        res["oracle_floor"] = _ms(oracle)
    elif not task.has_ideal_curve:
        res["oracle_floor"] = None
        res["note"] = (f"task {task.name!r} has no ideal curve: no oracle floor; scored against the held-out "
                       "recorded demonstrations only")
    res.update(_ms(scores))
    from ..planning.motion import execute_motion

    motion = execute_motion(planner.robot, W, q[:, 0], environment=[task.environment(k) for k in ctx], tol=tol)
    mm = motion_metrics(task, ctx, motion, [d.tip for d in demos])
    res["motion"] = {k: _ms(v) for k, v in mm.items()}
    res["motion"]["steps"] = int(motion.tip.shape[1])
    dense = dense_execution(planner.robot, task, ctx, q)
    no_ideal = dense["dense_frechet_m"] is None
    res["dense_frechet_to_ideal_m"] = None if no_ideal else _ms(dense["dense_frechet_m"])
    res["dense_off_surface_m"] = _ms(dense["off_surface_m"])
    res["max_ik_error_m"] = float(err.max())
    res["unreached"] = int((err > tol).any(-1).sum())
    res["seconds"] = time.perf_counter() - t0
    res["contexts"] = [{"context": c.tolist(), "waypoints": w.tolist(), "q": qq.tolist(), "executed": e.tolist(),
                        "ik_error": ee.tolist(), "score": float(s), "dense_frechet_m": None if df is None else float(df),
                        "off_surface_m": float(of)}
                       for c, w, qq, e, ee, s, df, of in zip(ctx, W, q, E, err, scores,
                                                             [None] * len(ctx) if no_ideal else dense["dense_frechet_m"],
                                                             dense["off_surface_m"])]
    for i, row in enumerate(res["contexts"]):
        row.update({k: float(v[i]) for k, v in mm.items()})
        mi = motion.index(i)  # up to its last waypoint
        row["trajectory"] = {"t": mi.t.tolist(), "q": mi.q.tolist(), "tip": mi.tip.tolist()}
    if oracle is not None:
        for row, o in zip(res["contexts"], oracle):
            row["oracle_floor"] = float(o)
    write_json_atomic(out, res)
    res["out"] = str(out)
    return res
