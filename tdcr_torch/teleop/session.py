"""The recording session behind ``tdcr teleop``: a virtual haptic handle, the robot following it
by IK, and demonstrations saved in the dataset format. No UI here (:mod:`tdcr_torch.teleop.app`
draws it in the browser); the session is driven by :meth:`TeleopSession.tick` and by handle
and button calls, from the browser, from UDP datagrams (:mod:`tdcr_torch.teleop.protocol`) or
from tests.

* **Following.** Every tick solves the IK for the handle position, warm-started from the last
  solution (a local bounded solve, ``restarts=0``, a few LM iterations: the handle moves little
  between ticks), so the robot's shape updates live. The IK rate (solves per second of solve
  time) and the tracking error ``|tip − handle|`` are kept for the UI. A handle out of reach
  leaves the tip at the closest configuration found.
* **Recording.** ``record`` starts a trace; each tick appends the time, the configuration, the
  tip ``= FK(q)`` (as for scripted demonstrations) and the handle (the commanded target);
  ``stop`` saves the trace as one demonstration (``source: "teleoperated"``, atomically, by
  :class:`~tdcr_torch.demos.DatasetWriter`) and moves to the next context from the task's
  sampler; ``discard`` drops the trace; ``next`` skips the context.
* **The body.** Where the task config's demonstrator has a ``clearance_barrier`` (the double
  sphere), each tick's IK is followed by the scripted demonstrator's clearance term
  (:func:`~tdcr_torch.tasks.clearance.keep_clear`: the redundancy moves the body out of the
  tissue while the tip stays). :meth:`update_body` reads the body's signed depth per node
  (:attr:`body_depth`, queried only where a :class:`~tdcr_torch.tasks.clearance.DepthBound`
  cannot tell it is clear) and its centerline penetration (``SessionState.penetration_m``); the
  app calls it at up to 10 Hz while a browser is connected and draws the nodes deeper than
  :data:`~tdcr_torch.tasks.clearance.PENETRATION_LIMIT` in red (the tick itself stays an IK).
* **Events.** ``on_event`` receives plain dicts (``context``, ``record``, ``saved``,
  ``discarded``, ``done``); the CLI prints them as JSON lines.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from ..demos.dataset import DatasetWriter, load_dataset
from ..robot import TendonRobot
from ..robot.ik import solve_ik
from ..tasks.base import Task
from ..tasks.clearance import PENETRATION_LIMIT, BodyMargins, ClearanceSettings, DepthBound, keep_clear
from .protocol import Mapping, Message

__all__ = ["TeleopSession", "SessionState"]


@dataclass
class SessionState:
    """What the UI shows: ``k`` saved of ``n``, whether recording, the live IK rate (Hz), the
    tracking error (m), samples in the current trace, the malformed-datagram count and the
    body's penetration (m)."""

    saved: int = 0
    n: int = 0
    recording: bool = False
    ik_rate_hz: float = 0.0
    tracking_error_m: float = 0.0
    samples: int = 0
    malformed: int = 0
    context_index: int = 0
    penetration_m: float = 0.0  # the body's centerline penetration into the tissue now (m)


@dataclass
class TeleopSession:
    """Args:
        task: the task (its sampler gives the contexts, its geometry the environment).
        out: dataset folder (created, or appended to: its task and robot must match).
        n: demonstrations to record; :attr:`done` after that many.
        robot: the robot (default: the task's).
        mapping: device to robot coordinates (UDP ``position`` and ``delta`` messages).
        seed: seed of the context sampler.
        split: dataset split of the recordings.
        ik_iters: LM iterations per tick.
        on_event: called with each event dict.
    """

    task: Task
    out: str | Path
    n: int = 20
    robot: TendonRobot | None = None
    mapping: Mapping = field(default_factory=Mapping)
    seed: int = 0
    split: str = "train"
    ik_iters: int = 8
    on_event: Callable[[dict], None] | None = None

    def __post_init__(self):
        if not isinstance(self.n, int) or self.n < 1:
            raise ValueError(f"--n: must be an integer >= 1, got {self.n!r}")
        self.robot = self.robot or TendonRobot(self.task.robot)
        self.writer = DatasetWriter(self.out, self.task, self.robot.spec)
        self._gen = torch.Generator().manual_seed(int(self.seed))
        self.state = SessionState(n=self.n, saved=0)
        self._start_n = len(load_dataset(self.out).demos) if (Path(self.out) / "demos").exists() else 0
        self._trace: list[tuple[float, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self._t0 = 0.0
        self._solve_time = 0.0
        self._solves = 0
        self.q = self.robot.home()
        self.tip = self.robot.fk(self.q).tip
        self.handle = self.tip.clone()
        barrier = float((self.task.config.get("demonstrator") or {}).get("clearance_barrier", 0.0) or 0.0)
        self.clearance = ClearanceSettings(barrier=barrier) if barrier > 0 else None
        self._step_lim = 0.05 * self.robot.q_span  # the clearance term's joint step per tick at most
        self.next_context()

    # ------------------------------------------------------------------ context
    def _emit(self, event: dict) -> None:
        if self.on_event is not None:
            self.on_event(event)

    def next_context(self) -> None:
        """Draw the next context and move the robot to its start point (cold IK from rest)."""
        self.kappa = self.task.sample_contexts(1, self._gen)[0]
        self.state.context_index += 1
        start = self.task.start(self.kappa).to(self.robot.dtype)
        sol = solve_ik(self.robot, start, self.robot.home(), restarts=8)
        self.q, self.tip = sol.q, sol.tip
        self.handle = self.tip.clone()
        self.environment = self.task.environment(self.kappa)
        self._bound = DepthBound(1)
        self.update_body()
        self._trace = []
        self.state.recording = False
        self.state.samples = 0
        self._emit(self.context_event())

    def context_event(self) -> dict:
        """The ``context`` event of the current context: its index, fields, start point and the
        tip the robot reached there."""
        return {"event": "context", "index": self.state.context_index, "context": self.task.context_dict(self.kappa),
                "kappa": [float(v) for v in self.kappa], "start": [float(v) for v in self.task.start(self.kappa)],
                "tip": [float(v) for v in self.tip]}

    @property
    def done(self) -> bool:
        return self.state.saved >= self.n

    # ------------------------------------------------------------------ handle
    def set_handle(self, p) -> None:
        """Handle position in the robot base frame (m); non-finite values are ignored."""
        t = torch.as_tensor(p, dtype=self.robot.dtype).reshape(3)
        if bool(torch.isfinite(t).all()):
            self.handle = t

    def nudge(self, d) -> None:
        """Move the handle by ``d`` (m, robot base frame)."""
        self.set_handle(self.handle + torch.as_tensor(d, dtype=self.robot.dtype).reshape(3))

    def apply(self, msg: Message) -> None:
        """A device message (positions and deltas through the mapping)."""
        if msg.type == "position":
            self.set_handle(self.mapping.position(msg.value))
        elif msg.type == "delta":
            self.nudge(self.mapping.delta(msg.value))
        elif msg.type == "button":
            self.button(msg.value)

    def button(self, name: str) -> None:
        {"record": self.record, "stop": self.stop, "discard": self.discard, "next": self.skip}[name]()

    # ------------------------------------------------------------------ following and recording
    def tick(self, now: float | None = None) -> None:
        """One IK solve towards the handle (warm-started) and, when recording, one sample."""
        t = time.perf_counter()
        sol = solve_ik(self.robot, self.handle, self.q, restarts=0, max_iter=self.ik_iters)
        dt = time.perf_counter() - t
        self._solve_time += dt
        self._solves += 1
        if self._solves >= 10:  # the rate over the last window of solves
            self.state.ik_rate_hz = self._solves / max(self._solve_time, 1e-9)
            self._solve_time, self._solves = 0.0, 0
        q = sol.q
        if self.clearance is not None:
            q = keep_clear(self.robot, q[None], self.handle[None], [self.environment], self.clearance, 1e-5,
                           self._step_lim, self._bound)[0]
        self.q = q
        self.tip = sol.tip if q is sol.q else self.robot.fk(q).tip
        self.state.tracking_error_m = float((self.tip - self.handle).norm())
        if self.state.recording:
            now = time.perf_counter() if now is None else now
            self._trace.append((now - self._t0, self.q.clone(), self.tip.clone(), self.handle.clone()))
            self.state.samples = len(self._trace)

    def update_body(self) -> None:
        """The body's signed depth per node (:attr:`body_depth`, m; where the body is clear, the
        :class:`~tdcr_torch.tasks.clearance.DepthBound`'s upper bound) and its centerline
        penetration."""
        res = self.robot.fk(self.q[None], check_bounds=False)
        s = res.s.double()
        m = BodyMargins()
        checked = ((s >= m.base) & (s <= s[..., -1:] - m.tip)).reshape(1, -1)
        pos = res.positions.double()
        ids = torch.zeros(1, dtype=torch.long)
        if bool(self._bound.clear_rows(ids, pos, checked, 0.0)[0]):  # clear: the bound (≤ 0) suffices
            self.body_depth = self._bound.depth[0] + torch.linalg.vector_norm(pos[0] - self._bound.positions[0], dim=-1)
        else:
            depth = self.environment.signed_depth(pos)
            self._bound.update(ids, pos, depth)
            self.body_depth = depth[0]
        self.body_checked = checked[0]
        top = torch.where(self.body_checked, self.body_depth, torch.full_like(self.body_depth, -torch.inf)).max()
        self.state.penetration_m = max(0.0, float(top))

    def penetrating_nodes(self) -> torch.Tensor:
        """Backbone nodes ``(P, 3)`` (m) within the checked margins whose depth in the tissue
        exceeds :data:`~tdcr_torch.tasks.clearance.PENETRATION_LIMIT` (drawn red by the app)."""
        pos = self.robot.fk(self.q[None], check_bounds=False).positions[0]
        return pos[self.body_checked & (self.body_depth > PENETRATION_LIMIT)]

    def record(self, now: float | None = None) -> None:
        if self.done or self.state.recording:
            return
        self._trace = []
        self._t0 = time.perf_counter() if now is None else now
        self.state.recording = True
        self.state.samples = 0
        self._emit({"event": "record", "index": self.state.context_index})

    def stop(self) -> Path | None:
        """Save the trace (at least 2 samples) as a demonstration; returns its path."""
        if not self.state.recording:
            return None
        self.state.recording = False
        trace, self._trace = self._trace, []
        if len(trace) < 2:
            self._emit({"event": "discarded", "reason": "fewer than 2 samples"})
            return None
        t = torch.tensor([s[0] for s in trace], dtype=torch.float64)
        t = t - t[0]
        if not bool((t[1:] > t[:-1]).all()):  # equal stamps from a coarse clock: keep them increasing
            t = t + torch.arange(len(t), dtype=torch.float64) * 1e-9
        q = torch.stack([s[1] for s in trace]).double()
        tip = torch.stack([s[2] for s in trace]).double()
        target = torch.stack([s[3] for s in trace]).double()
        path = self.writer.append(t=t, tip=tip, q=q, target=target, context=self.kappa, split=self.split,
                                  source="teleoperated", seed=None,
                                  extra={"teleop": {"samples": len(trace), "duration_s": float(t[-1]),
                                                    "max_tracking_error_m": float((tip - target).norm(dim=-1).max())}})
        self.state.saved += 1
        self._emit({"event": "saved", "path": str(path), "index": self._start_n + self.state.saved - 1,
                    "samples": len(trace)})
        if self.done:
            self._emit({"event": "done", "saved": self.state.saved})
        else:
            self.next_context()
        return path

    def discard(self) -> None:
        if self.state.recording:
            self.state.recording = False
            self._trace = []
            self.state.samples = 0
            self._emit({"event": "discarded", "reason": "discard"})

    def skip(self) -> None:
        """Next context without saving (drops a trace in progress)."""
        if self.state.recording:
            self.discard()
        if not self.done:
            self.next_context()

    def ideal_curve(self, n: int = 200) -> torch.Tensor | None:
        """The current context's ideal curve ``(n, 3)`` (m); ``None`` for a task without one (a
        scene of recorded demonstrations)."""
        return self.task.ideal_curve(self.kappa, n) if self.task.has_ideal_curve else None
