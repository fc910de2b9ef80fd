"""Load any trained model from a checkpoint and plan: context -> waypoints -> IK -> executed tip.

    >>> planner = load_planner("checkpoints/eight_mlp.ckpt")
    >>> plan = planner.plan([0.09, 0.0, 0.12, 0.02, 0.03, 1.0])
    >>> plan.waypoints.shape, plan.q.shape, plan.executed.shape, plan.ik_error.shape
    (torch.Size([9, 3]), torch.Size([9, 5]), torch.Size([9, 3]), torch.Size([9]))

Checkpoints are read with ``torch.load(weights_only=True)``: the model type and its
hyperparameters are plain types stored under ``checkpoint["tdcr"]``, so no class needs to be
named and nothing is unpickled.
"""

from __future__ import annotations

from typing import Mapping

import csv
import io
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from ..models import TrajectoryModel, build_model
from ..models.record import TaskInfo, checkpoint_meta
from ..robot import TendonRobot, robot_from_dict
from ..utils.io import write_text_atomic
from .execute import execute_waypoints
from ..tasks.clearance import PENETRATION_LIMIT
from .motion import ClearanceSettings, Motion, execute_motion

__all__ = ["Plan", "Planner", "load_planner"]


@dataclass
class Plan:
    """``waypoints (M, 3)`` predicted (m); ``q (M, n_q)`` the IK configuration trajectory;
    ``executed (M, 3)`` the tip at those configurations (m); ``ik_error (M,)`` (m), a waypoint
    counting as reached when it is within ``tol`` (the IK tolerance, m);
    ``warnings``: e.g. a context outside the training range."""

    context: Tensor
    waypoints: Tensor
    q: Tensor
    executed: Tensor
    ik_error: Tensor
    q_names: list[str]
    warnings: list[str] = field(default_factory=list)
    tol: float = 1e-5  # the IK tolerance the plan was executed to (Planner.plan's tol)
    motion: Motion | None = None  # the continuous motion (planning/motion.py), when executed

    def motion_failures(self, penetration_limit: float = PENETRATION_LIMIT) -> list[str]:
        """What went wrong in the motion, one phrase each: a step missed by more than ``tol``
        (m), or the body deeper than ``penetration_limit`` (m) in the tissue (centerline);
        empty when the motion is good or was not executed."""
        m = self.motion
        if m is None:
            return []
        out = []
        bad = (m.error > self.tol).nonzero()[:, 0]
        if bad.numel():
            out.append(f"{bad.numel()} of {len(m.error)} motion steps missed by up to {float(m.error.max()):.3g} m "
                       f"> {self.tol:g} m (first at t = {float(m.t[bad[0]]):.2f} s)")
        if m.penetration is not None:
            deep = (m.penetration > penetration_limit).nonzero()[:, 0]
            if deep.numel():
                out.append(f"the body enters the tissue by up to {float(m.penetration.max()):.3g} m "
                           f"> {penetration_limit:g} m during {deep.numel()} of {len(m.error)} steps")
        return out

    @property
    def unreached(self) -> list[int]:
        """Indices of the waypoints the IK did not reach within ``tol`` (m)."""
        return (self.ik_error > self.tol).nonzero()[:, 0].tolist()

    def to_dict(self) -> dict:
        out = {"context": self.context.tolist(), "waypoints": self.waypoints.tolist(), "q_names": self.q_names,
               "q": self.q.tolist(), "executed": self.executed.tolist(), "ik_error": self.ik_error.tolist(),
               "max_ik_error": float(self.ik_error.max()), "ik_tol": self.tol, "unreached": self.unreached,
               "warnings": self.warnings}
        if self.motion is not None:
            out["trajectory"] = self.motion.to_dict()
            out["motion_failures"] = self.motion_failures()
        return out

    def save(self, path: str | Path) -> Path:
        """``.json`` (everything) or ``.csv`` (one row per waypoint); written atomically."""
        path = Path(path)
        if path.suffix.lower() == ".csv":
            buf = io.StringIO()
            w = csv.writer(buf)
            w.writerow(["waypoint", "x", "y", "z", *self.q_names, "executed_x", "executed_y", "executed_z",
                        "ik_error"])
            for j in range(len(self.waypoints)):
                w.writerow([j, *self.waypoints[j].tolist(), *self.q[j].tolist(), *self.executed[j].tolist(),
                            float(self.ik_error[j])])
            write_text_atomic(path, buf.getvalue())
        elif path.suffix.lower() == ".json":
            write_text_atomic(path, json.dumps(self.to_dict(), indent=2))
        else:
            raise ValueError(f"--out: expected a .json or .csv path, got {path}")
        return path


class Planner:
    """A trained model with its task/robot description (:class:`~tdcr_torch.models.record.TaskInfo`)."""

    def __init__(self, model: TrajectoryModel, task_info: TaskInfo | dict):
        self.model = model.eval()
        self.info = TaskInfo.from_dict(task_info)
        self.kind = model.kind
        self.robot = TendonRobot(robot_from_dict(self.info.robot, "checkpoint"))
        self._task = None

    def task_model(self):
        """The task the model was trained for, rebuilt from the checkpoint's task config (its
        environment keeps the motion's body clear); ``None`` where the config no longer builds."""
        if self._task is None and self.info.task_config:
            from ..tasks import task_from_dict

            try:
                self._task = task_from_dict(self.info.task_config, "checkpoint task_config")
            except ValueError:
                self._task = None
        return self._task

    @property
    def task(self) -> str:
        return self.info.task

    @property
    def context_names(self) -> list[str]:
        return list(self.info.context_names)

    def check_context(self, context) -> Tensor:
        try:
            k = torch.as_tensor(context, dtype=torch.float64)
        except (TypeError, ValueError):
            raise ValueError(f"context: expected numbers, got {context!r}") from None
        if k.ndim == 1:
            k = k[None]
        n = self.model.context_dim
        if k.ndim != 2 or k.shape[-1] != n:
            names = f" {self.context_names}" if self.context_names else ""
            raise ValueError(f"context: expected {n} values{names}, got shape {tuple(k.shape)}")
        if not bool(torch.isfinite(k).all()):
            raise ValueError("context: contains NaN or inf")
        return k

    def range_warnings(self, k: Tensor) -> list[str]:
        lo, hi = self.info.context_min, self.info.context_max
        if lo is None or hi is None:
            return []
        lo, hi = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)
        span = (hi - lo).clamp_min(1e-12)
        out = []
        for i, kk in enumerate(k):
            bad = ((kk < lo - 1e-9 * span) | (kk > hi + 1e-9 * span)).nonzero()[:, 0].tolist()
            if bad:
                names = [self.context_names[j] if j < len(self.context_names) else str(j) for j in bad]
                out.append(f"context {i}: {', '.join(names)} outside the training range "
                           f"[{', '.join(f'{float(lo[j]):.4g}..{float(hi[j]):.4g}' for j in bad)}]; extrapolating")
        return out

    @torch.no_grad()
    def predict(self, context) -> Tensor:
        """Waypoints ``(B, M, 3)`` for contexts ``(B, k)`` or ``(k,)``."""
        return self.model(self.check_context(context)).double()

    @torch.no_grad()
    def plan(self, context, ik_restarts: int = 8, tol: float = 1e-5, motion: bool = True,
             clearance: ClearanceSettings | None = ClearanceSettings(), step: float = 1e-3) -> Plan | list[Plan]:
        """Predict, then execute: the waypoints by bounded IK (sequential, warm-started, position
        tolerance ``tol`` in m; the paper's execution, what the waypoint scores see) and, with
        ``motion``, the whole path as a continuous motion from the first waypoint's configuration
        (:func:`~tdcr_torch.planning.motion.execute_motion`: steps of at most ``step`` m, the body
        kept out of the task's tissue by ``clearance``). One :class:`Plan` per context (a single one
        for a ``(k,)`` context)."""
        single = torch.as_tensor(context).ndim == 1
        k = self.check_context(context)
        warns = self.range_warnings(k)
        for w in warns:
            warnings.warn(w, stacklevel=2)
        W = self.model(k).double()
        q, tip, err = execute_waypoints(self.robot, W, first_restarts=ik_restarts, tol=tol)
        mo = None
        if motion:
            task = self.task_model()
            envs = None if task is None else [task.environment(kk) for kk in k]
            mo = execute_motion(self.robot, W, q[:, 0], environment=envs, clearance=clearance, step=step, tol=tol)
        plans = [Plan(k[i], W[i], q[i], tip[i], err[i], list(self.robot.spec.q_names),
                      [w for w in warns if w.startswith(f"context {i}:")], tol, None if mo is None else mo.index(i))
                 for i in range(len(k))]
        return plans[0] if single else plans


def load_planner(path: str | Path, kind: str | None = None, task: str | None = None) -> Planner:
    """Restore any of the three model types from a checkpoint (``weights_only=True``); ``kind``
    and ``task``, when given, must match what the checkpoint holds (else ``ValueError``)."""
    try:
        ckpt = checkpoint_meta(path, kind=kind, task=task)
    except ValueError as e:
        raise ValueError(str(e).replace("ckpt_path:", "--ckpt:", 1)) from None
    meta = ckpt["tdcr"]
    try:
        model = build_model(meta["kind"], **meta["model_hparams"])
        state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
        model.load_state_dict(state)
    except (TypeError, KeyError, RuntimeError) as e:
        raise ValueError(f"{path}: checkpoint does not match its model ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:160]})") from None
    if model.closed_form and not bool(model.fitted):
        raise ValueError(f"{path}: the {meta['kind']} model in this checkpoint was never fitted")
    planner = Planner(model.double() if model.closed_form else model, meta["task_info"])
    spec = (planner.info.task_config or {}).get("task")
    if isinstance(spec, Mapping):  # a plug-in task: its class must import (one line otherwise)
        from ..tasks import task_class

        task_class(spec, f"{path}: task_config")
    return planner
