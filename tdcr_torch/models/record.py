"""The record a trained model carries: what it was trained for (:class:`TaskInfo`) and how a
checkpoint is read and checked (:func:`checkpoint_meta`). Plain types only, so a checkpoint loads
with ``torch.load(weights_only=True)``; no Lightning import (``tdcr plan`` stays light).

Checkpoint layout (``format`` 1): Lightning's usual keys plus ``checkpoint["tdcr"] = {"format",
"kind", "model_hparams", "task_info"}``; the model's tensors are the ``model.*`` entries of
``state_dict``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

__all__ = ["TaskInfo", "checkpoint_meta", "check_checkpoint", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class TaskInfo:
    """What a trained model was trained for; carried by every checkpoint (``checkpoint["tdcr"]``).

    Attributes:
        task: task name (``eight``, ``double_sphere``, ``pleural``).
        task_config: the task's config mapping (as in ``configs/tasks/<task>.yaml``).
        robot: the robot specification as a plain mapping (:func:`tdcr_torch.robot.robot_from_dict`).
        context_names: names of the context entries, in order.
        keyframes: waypoints ``M`` per trajectory.
        data_dir: the dataset folder it was trained on.
        context_min, context_max: per-entry range of the training contexts (SI units).
        n_train, n_val: demonstrations used for fitting and for validation.
    """

    task: str
    robot: dict[str, Any]
    context_names: list[str]
    keyframes: int
    task_config: dict[str, Any] = field(default_factory=dict)
    data_dir: str = ""
    context_min: list[float] | None = None
    context_max: list[float] | None = None
    n_train: int = 0
    n_val: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any, source: str = "checkpoint") -> "TaskInfo":
        """Parse the stored mapping; a missing or wrongly typed field raises ``ValueError`` naming it."""
        if isinstance(d, TaskInfo):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"{source}: field 'task_info': expected a mapping, got {type(d).__name__}")
        for k, typ in (("task", str), ("robot", dict), ("context_names", list), ("keyframes", int)):
            if not isinstance(d.get(k), typ):
                raise ValueError(f"{source}: field 'task_info.{k}': expected {typ.__name__}, got {d.get(k)!r:.60}")
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


def check_checkpoint(ckpt: Any, source: str, kind: str | None = None, task: str | None = None) -> dict[str, Any]:
    """Check a loaded checkpoint dict: it has the tdcr record, and (when given) holds a ``kind``
    model trained on ``task``. Returns ``ckpt``; raises ``ValueError`` naming ``source``."""
    meta = ckpt.get("tdcr") if isinstance(ckpt, dict) else None
    if not isinstance(meta, dict) or "kind" not in meta or "state_dict" not in ckpt:
        raise ValueError(f"{source}: not a tdcr checkpoint (no 'tdcr' metadata)")
    info = TaskInfo.from_dict(meta.get("task_info"), source)
    if kind is not None and meta["kind"] != kind:
        raise ValueError(f"{source}: holds a {meta['kind']} model, but the config asks for {kind}")
    if task is not None and info.task != task:
        raise ValueError(f"{source}: was trained on the {info.task} task, but the data is of the {task} task")
    return ckpt


def checkpoint_meta(path, kind: str | None = None, task: str | None = None) -> dict[str, Any]:
    """Read a tdcr checkpoint (``weights_only`` load, nothing unpickled) and check it with
    :func:`check_checkpoint`. Returns the checkpoint dict; raises ``ValueError`` naming the file
    when it is missing, truncated or foreign, or holds another model ``kind`` or ``task``."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"ckpt_path: file not found: {p}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, corrupt, or needs unpickling of foreign classes
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{p}: not a readable tdcr checkpoint ({type(e).__name__}: {first[:160]})") from None
    return check_checkpoint(ckpt, str(p), kind=kind, task=task)
