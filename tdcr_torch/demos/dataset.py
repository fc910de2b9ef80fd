"""The demonstration dataset: a documented, versioned, pickle-free on-disk format.

Layout (format ``tdcr-demos``, version 1)::

    DIR/
      dataset.json            dataset header (written once, atomically)
      demos/000000.npz        one demonstration per file (written atomically)
      demos/000001.npz
      ...

``dataset.json``::

    {"format": "tdcr-demos", "version": 1,
     "task": {"task": "eight", "robot": "paper_plane", "context_names": [...], "protocol": {...},
              "config": {...}},
     "robot": {...robot spec in the YAML schema...}, "robot_digest": "sha256...",
     "n_q": 5, "q_names": ["tau_1", ...], "created": "2026-12-13T00:00:00Z"}

Each ``demos/NNNNNN.npz`` (``numpy.load(..., allow_pickle=False)`` reads it) holds

==========  ===========  =====================================================
key         shape        meaning
==========  ===========  =====================================================
t           (T,)         time stamps (s), increasing, from 0
tip         (T, 3)       tip positions (m, robot base frame), tip = FK(q)
q           (T, n_q)     configurations [τ_1..τ_N, ℓ, β] (N, m, rad)
target      (T, 3)       commanded tip positions (m); equal to tip if unknown
context     (k,)         context vector κ (named in ``meta``)
meta        () str       JSON: index, split ("train"/"test"), source ("scripted"/
                         "teleoperated"), seed, task, robot_digest, context (named
                         fields), context_names, created
==========  ===========  =====================================================

Writes go to a temporary file in the same folder, are flushed and fsync'ed, then linked into
place under a name that must not exist yet (``os.link`` fails rather than overwrite). A writer
killed at any moment therefore leaves every previously saved demonstration intact and at most one
stray ``*.tmp`` file, which readers ignore; several writers may append to one dataset at once.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor

from ..robot.lie import wrap_angle
from ..robot.spec import RobotSpec, robot_from_dict
from ..tasks.base import Task, arc_length_samples, resample_polyline
from ..utils.io import default_file_mode, write_json_atomic

__all__ = ["FORMAT", "VERSION", "Demo", "DemoDataset", "DatasetWriter", "load_dataset"]

FORMAT = "tdcr-demos"
VERSION = 1
_KEYS = ("t", "tip", "q", "target", "context", "meta")


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@dataclass
class Demo:
    """One demonstration (float64 tensors; see the module docstring for shapes and units)."""

    t: Tensor
    tip: Tensor
    q: Tensor
    target: Tensor
    context: Tensor
    meta: dict[str, Any]
    path: Path | None = None

    @property
    def split(self) -> str:
        return self.meta.get("split", "train")

    def keyframes(self, m: int) -> Tensor:
        """``m`` tip waypoints equally spaced in arc length ``(m, 3)`` (the paper's keyframes)."""
        return resample_polyline(self.tip, m)

    def keyframe_q(self, m: int, rotation: bool) -> Tensor:
        """The recorded configurations at the keyframes ``(m, n_q)``: ``q`` sampled where
        :meth:`keyframes` samples the tip (linear between samples; with ``rotation`` the last
        entry ``β`` is interpolated the shorter way round and wrapped into ``[−π, π)``)."""
        i, w = arc_length_samples(self.tip, m)
        if len(self.q) == 1:
            return self.q[:1].expand(m, -1).clone()
        a, b = self.q[i - 1], self.q[i]
        d = b - a
        if rotation:
            d[:, -1] = wrap_angle(d[:, -1])
        out = a + w[:, None] * d
        if rotation:
            out[:, -1] = wrap_angle(out[:, -1])
        return out

    def dense(self, m: int = 100) -> Tensor:
        """A dense arc-length resampling ``(m, 3)`` (pauses removed)."""
        return resample_polyline(self.tip, m)

    def resample_time(self, m: int) -> Tensor:
        """``m`` tip positions equally spaced in time ``(m, 3)`` (pauses kept)."""
        t = torch.linspace(float(self.t[0]), float(self.t[-1]), m, dtype=torch.float64)
        i = torch.searchsorted(self.t, t, right=True).clamp(1, len(self.t) - 1)
        t0, t1 = self.t[i - 1], self.t[i]
        w = ((t - t0) / (t1 - t0).clamp_min(1e-300)).clamp(0, 1)[:, None]
        return self.tip[i - 1] + w * (self.tip[i] - self.tip[i - 1])


class DemoDataset:
    """A loaded, validated dataset: ``header`` (``dataset.json``) and ``demos`` (sorted by index)."""

    def __init__(self, root: Path, header: dict[str, Any], demos: list[Demo]):
        self.root, self.header, self.demos = root, header, demos

    def __len__(self) -> int:
        return len(self.demos)

    def __iter__(self) -> Iterator[Demo]:
        return iter(self.demos)

    def __getitem__(self, i) -> Demo:
        return self.demos[i]

    @property
    def task_name(self) -> str:
        return self.header["task"]["task"]

    @property
    def context_names(self) -> list[str]:
        return list(self.header["task"]["context_names"])

    def task(self) -> Task:
        """The task the dataset was recorded for, rebuilt from its saved config (the shipped task
        of that name where the saved config no longer parses, e.g. a mesh file that moved; a
        plug-in task's class must import, see :func:`tdcr_torch.tasks.task_class`)."""
        from ..tasks import load_task, task_from_dict

        cfg = self.header["task"].get("config") or {"task": self.task_name}
        try:
            return task_from_dict(cfg, str(self.root / "dataset.json"))
        except ValueError:
            if not isinstance(cfg.get("task"), str):  # a plug-in task: no shipped one to fall back on
                raise
            return load_task(self.task_name)

    def robot_spec(self) -> RobotSpec:
        return robot_from_dict(self.header["robot"], source=str(self.root / "dataset.json"))

    def split(self, name: str | None) -> list[Demo]:
        return [d for d in self.demos if name is None or d.split == name]

    def contexts(self, split: str | None = None) -> Tensor:
        """Contexts ``(n, k)`` of a split (``None``: all)."""
        ds = self.split(split)
        if not ds:
            return torch.zeros(0, len(self.context_names), dtype=torch.float64)
        return torch.stack([d.context for d in ds])

    def keyframes(self, m: int, split: str | None = None) -> Tensor:
        """Keyframes ``(n, m, 3)`` of a split."""
        ds = self.split(split)
        if not ds:
            return torch.zeros(0, m, 3, dtype=torch.float64)
        return torch.stack([d.keyframes(m) for d in ds])


class DatasetWriter:
    """Creates (or opens) a dataset folder and appends demonstrations one at a time.

    Args:
        root: dataset folder (created if missing).
        task: the task the demonstrations are of.
        robot: the robot spec used to record them.

    Opening an existing folder checks that its task and robot match.
    """

    def __init__(self, root: str | Path, task: Task, robot: RobotSpec):
        self.root = Path(root)
        self.task = task
        self.robot = robot
        (self.root / "demos").mkdir(parents=True, exist_ok=True)
        hp = self.root / "dataset.json"
        header = {"format": FORMAT, "version": VERSION, "task": task.describe(), "robot": robot.to_dict(),
                  "robot_digest": robot.digest(), "n_q": robot.n_q, "q_names": list(robot.q_names),
                  "created": _now()}
        if hp.exists():
            old = _read_header(hp)
            if old["task"]["task"] != task.name:
                raise ValueError(f"{hp}: holds task {old['task']['task']!r}, not {task.name!r}")
            if old["robot_digest"] != robot.digest():
                raise ValueError(f"{hp}: recorded with a different robot (digest {old['robot_digest'][:12]}...)")
            self.header = old
        else:
            write_json_atomic(hp, header)
            self.header = header

    def _next_index(self) -> int:
        idx = [int(p.stem) for p in (self.root / "demos").glob("*.npz") if p.stem.isdigit()]
        return max(idx) + 1 if idx else 0

    def append(self, *, t, tip, q, context, target=None, split: str = "train", source: str = "scripted",
               seed: int | None = None, extra: dict[str, Any] | None = None) -> Path:
        """Validate and save one demonstration; returns its path."""
        t = np.asarray(torch.as_tensor(t, dtype=torch.float64))
        tip = np.asarray(torch.as_tensor(tip, dtype=torch.float64))
        q = np.asarray(torch.as_tensor(q, dtype=torch.float64))
        context = np.asarray(torch.as_tensor(context, dtype=torch.float64))
        target = tip.copy() if target is None else np.asarray(torch.as_tensor(target, dtype=torch.float64))
        if split not in ("train", "val", "test"):
            raise ValueError(f"split: expected 'train', 'val' or 'test', got {split!r}")
        if source not in ("scripted", "teleoperated"):
            raise ValueError(f"source: expected 'scripted' or 'teleoperated', got {source!r}")
        arrays = {"t": t, "tip": tip, "q": q, "target": target, "context": context}
        _check_arrays(arrays, self.header, "demonstration")
        names = self.task.context_names
        meta = {"split": split, "source": source, "seed": seed, "task": self.task.name,
                "robot_digest": self.header["robot_digest"], "context_names": names,
                "context": self.task.context_dict(torch.as_tensor(context)), "created": _now(), **(extra or {})}
        d = self.root / "demos"
        while True:
            i = self._next_index()
            meta["index"] = i
            final = d / f"{i:06d}.npz"
            buf = io.BytesIO()
            np.savez(buf, **arrays, meta=np.array(json.dumps(meta)))
            fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{i:06d}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(buf.getvalue())
                    f.flush()
                    os.fsync(f.fileno())
                os.chmod(tmp, default_file_mode())
                try:
                    os.link(tmp, final)  # fails if another writer took this index
                except FileExistsError:
                    continue
                _fsync_dir(d)
                return final
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover (platforms without directory fds)
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_header(hp: Path) -> dict[str, Any]:
    try:
        h = json.loads(hp.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{hp}: not a readable dataset header: {e}") from None
    if not isinstance(h, dict) or h.get("format") != FORMAT:
        raise ValueError(f"{hp}: not a {FORMAT} dataset header")
    if h.get("version") != VERSION:
        raise ValueError(f"{hp}: format version {h.get('version')!r}, this code reads version {VERSION}")
    for k in ("task", "robot", "robot_digest", "n_q"):
        if k not in h:
            raise ValueError(f"{hp}: header lacks '{k}'")
    return h


def _check_arrays(a: dict[str, np.ndarray], header: dict[str, Any], where: str) -> None:
    t, tip, q, target, ctx = a["t"], a["tip"], a["q"], a["target"], a["context"]
    T = t.shape[0] if t.ndim == 1 else -1
    k = len(header["task"]["context_names"])
    problems = []
    if t.ndim != 1 or T < 2:
        problems.append(f"t: expected (T,) with T >= 2, got {t.shape}")
    else:
        if not np.all(np.diff(t) > 0):
            problems.append("t: time stamps must increase")
        if tip.shape != (T, 3):
            problems.append(f"tip: expected ({T}, 3), got {tip.shape}")
        if q.shape != (T, header["n_q"]):
            problems.append(f"q: expected ({T}, {header['n_q']}), got {q.shape}")
        if target.shape != (T, 3):
            problems.append(f"target: expected ({T}, 3), got {target.shape}")
    if ctx.shape != (k,):
        problems.append(f"context: expected ({k},), got {ctx.shape}")
    for name, arr in a.items():
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            problems.append(f"{name}: contains NaN or inf")
    if problems:
        raise ValueError(f"{where}: " + "; ".join(problems))


def _read_demo(p: Path, header: dict[str, Any]) -> Demo:
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in _KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{p}: missing arrays {missing}")
            a = {k: z[k] for k in _KEYS}
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{p}: corrupt demonstration file: {e}") from None
    except ValueError as e:
        if str(e).startswith(str(p)):
            raise
        raise ValueError(f"{p}: corrupt demonstration file: {e}") from None
    try:
        meta = json.loads(str(a.pop("meta")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: unreadable meta: {e}") from None
    if meta.get("task") != header["task"]["task"]:
        raise ValueError(f"{p}: demonstration of task {meta.get('task')!r}, dataset is {header['task']['task']!r}")
    if meta.get("robot_digest") != header["robot_digest"]:
        raise ValueError(f"{p}: recorded with a different robot than the dataset header says")
    _check_arrays(a, header, str(p))
    ts = {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float64)) for k, v in a.items()}
    return Demo(meta=meta, path=p, **ts)


def load_dataset(root: str | Path) -> DemoDataset:
    """Load and validate a dataset folder; errors name the offending file."""
    root = Path(root)
    hp = root / "dataset.json"
    if not hp.exists():
        raise ValueError(f"{root}: not a dataset (no dataset.json)")
    header = _read_header(hp)
    files = sorted(p for p in (root / "demos").glob("*.npz") if p.stem.isdigit())
    demos = [_read_demo(p, header) for p in files]
    return DemoDataset(root, header, demos)
