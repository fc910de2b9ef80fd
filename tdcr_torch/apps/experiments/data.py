"""The experiments' data: a fresh protocol per task and dataset seed, generated once and cached."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ...demos import generate, load_dataset
from ...tasks import load_task

__all__ = ["CONTEXT_STARTS", "Split", "dataset", "dataset_dir", "prefetch"]


#: the context a model sees (``context_start``): the task's nominal start ``p_ref`` (what the
#: demonstration was asked for) or the demonstration's recorded first keyframe (the authors')
CONTEXT_STARTS = ("nominal", "recorded")


@dataclass
class Split:
    """Demonstrations of one split: ``contexts (n, k)``, ``keyframes (n, M, 3)`` (m), the
    recorded configurations at the keyframes ``q (n, M, n_q)`` (or ``None``), and the contexts
    with the recorded start (:meth:`~tdcr_torch.tasks.base.Task.recorded_context`)
    ``recorded (n, k)`` (or ``None``), and the recorded tip paths ``tips`` (``n`` of ``(T_i, 3)``,
    m; or ``None``): the whole motions the motion experiment trains on and scores against."""

    contexts: torch.Tensor
    keyframes: torch.Tensor
    q: torch.Tensor | None = None
    recorded: torch.Tensor | None = None
    tips: list | None = None

    def rows(self, start: int, stop: int) -> "Split":
        """Demonstrations ``start:stop`` (nested subsets of one pool: the first D)."""
        sl = slice(start, stop)
        return Split(self.contexts[sl], self.keyframes[sl], None if self.q is None else self.q[sl],
                     None if self.recorded is None else self.recorded[sl], None if self.tips is None else self.tips[sl])

    def dense(self, m: int) -> "Split":
        """This split with its keyframes at ``m`` points of the recorded tip paths (equally spaced
        in arc length, as the task's keyframes) and no keyframe configurations."""
        from ...tasks.base import resample_polyline

        if self.tips is None:
            raise ValueError("dense: this split has no recorded tip paths")
        return Split(self.contexts, torch.stack([resample_polyline(t, m) for t in self.tips]), None, self.recorded,
                     self.tips)

    def inputs(self, context_start: str = "nominal") -> torch.Tensor:
        """The contexts a model sees under ``context_start`` (:data:`CONTEXT_STARTS`)."""
        if context_start not in CONTEXT_STARTS:
            raise ValueError(f"context_start: expected one of {CONTEXT_STARTS}, got {context_start!r}")
        if context_start == "recorded":
            if self.recorded is None:
                raise ValueError("context_start: this split has no recorded starts")
            return self.recorded
        return self.contexts

    def seen_as(self, context_start: str) -> "Split":
        """This split with :meth:`inputs` as its contexts (what a model trains on)."""
        return Split(self.inputs(context_start), self.keyframes, self.q, self.recorded, self.tips)


def _canonical(config) -> str:
    return json.dumps(json.loads(json.dumps(config, default=str)), sort_keys=True)


def dataset_dir(cache: Path, task_name: str, seed: int, budget) -> Path:
    """Where the protocol of ``task_name`` for dataset seed ``seed`` and ``budget`` is cached."""
    return cache / f"{task_name}_seed{seed}_{budget.n_train[task_name]}_{budget.n_test[task_name]}"


def dataset(task_name: str, seed: int, budget, cache: Path, progress: bool = False) -> tuple[Any, Split, Split]:
    """The task and its training and test splits for dataset seed ``seed`` (``budget.n_train``,
    ``budget.n_test`` demonstrations), generated into ``cache`` where missing."""
    task = load_task(task_name)
    out = dataset_dir(cache, task_name, seed, budget)
    ds = load_dataset(out) if (out / "dataset.json").exists() else None
    if ds is not None and _canonical(ds.header["task"].get("config")) != _canonical(task.config):
        shutil.rmtree(out)  # recorded for another task config (layout, demonstrator): a stale cache
        ds = None
    have = (len(ds.split("train")), len(ds.split("test"))) if ds else (0, 0)
    if have[0] < budget.n_train[task_name]:
        generate(task, n=budget.n_train[task_name] - have[0], seed=seed, out=out, split="train", progress=progress)
    if have[1] < budget.n_test[task_name]:
        generate(task, n=budget.n_test[task_name] - have[1], seed=seed, out=out, split="test", progress=progress)
    ds = load_dataset(out)
    M = task.protocol.keyframes
    tr = [d for d in ds.split("train")][: budget.n_train[task_name]]
    te = [d for d in ds.split("test")][: budget.n_test[task_name]]
    rot = bool(ds.robot_spec().rotation)

    def split(demos):
        K, T = torch.stack([d.context for d in demos]), torch.stack([d.keyframes(M) for d in demos])
        return Split(K, T, torch.stack([d.keyframe_q(M, rot) for d in demos]), task.recorded_context(K, T[:, 0]),
                     [d.tip.double() for d in demos])
    return task, split(tr), split(te)


def _make(task_name: str, seed: int, budget, cache: Path) -> None:
    """A worker-process job: make (or check) one cached protocol (one thread: the demonstrator's
    batches are small, and two such jobs run side by side on the two cores)."""
    torch.set_num_threads(1)
    dataset(task_name, seed, budget, cache)


def prefetch(task_names, budget, cache: Path, pool, progress: bool = False) -> None:
    """Make every protocol the experiment will read (each task, each dataset seed) in ``pool``
    (a process pool) before the cells run, two at a time; the demonstrations are the same as made
    one by one (each is seeded by itself)."""
    from concurrent.futures import as_completed

    from tqdm.auto import tqdm

    jobs = [pool.submit(_make, t, s, budget, cache) for t in task_names for s in range(budget.seeds)]
    for j in tqdm(as_completed(jobs), total=len(jobs), desc="protocols", file=sys.stderr, disable=not progress,
                  leave=False):
        j.result()
