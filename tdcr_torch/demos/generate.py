"""Generate scripted demonstration datasets (the paper's protocols as presets)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import torch

from ..robot import TendonRobot
from ..tasks import Task, load_task
from .dataset import DatasetWriter, load_dataset
from .demonstrator import DemonstratorConfig, ScriptedDemonstrator
from .human import PERSONAS

__all__ = ["generate", "context_stream", "MAX_LEVEL"]

MAX_LEVEL = 5.0  # random-variation level: beyond ~5x the default the demonstrations leave the workspace


def context_stream(task: Task, n: int, seed: int, split: str) -> torch.Tensor:
    """Contexts of a split: train and test contexts come from independent streams of ``seed``,
    so test contexts are always fresh. ``(n, k)``."""
    offset = {"train": 0, "val": 1, "test": 2}[split]
    g = torch.Generator().manual_seed(int(seed) * 1009 + offset)
    return task.sample_contexts(n, g)


def generate(task: Task | str, n: int | None = None, seed: int = 0, out: str | Path = "data/demos", *,
             split: str = "train", protocol: bool = False, level: float | None = None, persona: str | None = None,
             batch: int = 50, progress: bool = True) -> Path:
    """Record scripted demonstrations into a dataset folder (appending if it exists).

    Args:
        task: a task or its name / YAML file.
        n: number of demonstrations (default: the protocol's count for ``split``).
        seed: master seed; demonstration ``i`` of a split uses its own seed derived from it.
        out: dataset folder.
        split: ``train`` or ``test`` (ignored with ``protocol``).
        protocol: record the paper's protocol: ``n_train`` training and ``n_test`` test
            demonstrations (test contexts are fresh draws).
        level: demonstrator random-variation level (default: the task config's, 1.0); 0 keeps
            each persona's deterministic style.
        persona: one shipped persona for every demonstration (default: the task config's mix,
            ``demonstrator.personas``); ``ideal`` traces the ideal curve exactly.
        batch: demonstrations tracked in parallel.
    """
    if isinstance(task, str):
        task = load_task(task)
    if not task.has_ideal_curve:
        raise ValueError(f"--task: task {task.name!r} has no ideal curve to script (its demonstrations are "
                         "recorded): record them with tdcr teleop")
    robot = TendonRobot(task.robot)
    cfg = DemonstratorConfig.from_dict(task.config.get("demonstrator"), task.name)
    if level is not None:
        if not 0 <= level <= MAX_LEVEL:
            raise ValueError(f"level: must be in [0, {MAX_LEVEL}] (1 = the default variation), got {level}")
        cfg = replace(cfg, level=float(level))
    cfg = cfg.with_persona(persona)
    demo = ScriptedDemonstrator(task, robot, cfg)
    writer = DatasetWriter(out, task, robot.spec)
    plan = ([("train", task.protocol.n_train), ("test", task.protocol.n_test)] if protocol
            else [(split, task.protocol.n_train if (n is None and split == "train") else
                   task.protocol.n_test if n is None else int(n))])
    existing = load_dataset(out)
    try:
        for sp, count in plan:
            if count <= 0:
                continue
            # the first ``count`` of this seed's stream not saved yet: a batch is saved as its traces
            # end (shorter first), so an interrupted one may have left any of its demonstrations
            base = int(seed) * 1_000_003 + {"train": 0, "val": 500_000, "test": 900_000}[sp]
            saved = {int(d.meta["seed"]) - base for d in existing.split(sp) if d.meta.get("seed") is not None}
            todo = [i for i in range(len(saved) + count) if i not in saved][:count]
            contexts = context_stream(task, todo[-1] + 1, seed, sp)[todo]
            seeds = [base + i for i in todo]
            for b0 in range(0, count, batch):
                # each demonstration is saved (atomically) the moment its own trace ends
                for r in demo.demonstrate_iter(contexts[b0:b0 + batch], seeds[b0:b0 + batch], progress=progress):
                    writer.append(t=r.t, tip=r.tip, q=r.q, target=r.target, context=r.context, split=sp,
                                  source="scripted", seed=r.seed,
                                  extra={"persona": r.persona, "persona_style": PERSONAS[r.persona].to_dict(),
                                         "demonstrator": cfg.to_dict(), "max_ik_error_m": float(r.error.max()),
                                         "mean_ik_error_m": float(r.error.mean())})
                if progress:
                    print(f"[demos] {task.name} {sp}: {min(b0 + batch, count)}/{count} saved to {out}",
                          file=sys.stderr)
    except KeyboardInterrupt:
        # counted from the dataset on disk: Ctrl-C may land between a demonstration's (atomic) save
        # and the counter's increment
        held = len(load_dataset(out))
        saved = held - len(existing)
        print(f"[demos] interrupted: {saved} demonstration{'s' if saved != 1 else ''} of this run saved to {out} "
              f"(the dataset holds {held}); run the same command again to add more",
              file=sys.stderr, flush=True)
        raise
    return Path(out)
