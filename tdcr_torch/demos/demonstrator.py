"""A scripted demonstrator that imitates a person teleoperating the robot.

For a context it follows the task's ideal curve with human-like variation, and drives the tip
through IK, so every recorded tip position is feasible: ``tip = FK(q)`` of the recorded ``q``.

Variation (each scaled by ``level``; ``level = 0`` traces the ideal curve exactly):

* **drift**: smooth, low-frequency deviation across the curve (in the surface's tangent plane,
  perpendicular to the direction of travel) and a little along it: a sum of ``drift_modes``
  sinusoids of the arc-length fraction with random phases and ``1/k`` amplitudes, RMS
  ``drift_rms``;
* **tremor**: a few sinusoids at 8–12 Hz (physiological tremor) in time, RMS ``tremor_rms``;
* **off-surface**: a small, slow deviation along the surface normal (pressing/lifting), RMS
  ``normal_rms`` (a person with haptic feedback stays close to the surface);
* **speed**: the progress rate along the curve is modulated by ``±speed_variation`` (random
  low-frequency profile), the whole demonstration runs ``duration × U(0.8, 1.2)`` seconds;
* **pauses**: ``n_pauses`` (random in the range) dwells of ``pause_s`` seconds at random places;
* **start**: the first point is off by ``start_rms`` in the tangent plane; the offset fades out
  over the first 10 % of the curve.

Tracking is a local IK solve from the previous configuration (continuous motion); where that
gets stuck more than ``10 ik_tol`` away (a local minimum or a tension bound), the step is solved
again with random restarts and the better solution kept. Each demonstration has its own generator
seeded from ``(seed, index)``, so a demonstration is
reproducible whatever the batch it was generated in. Demonstrations of one call are tracked in
parallel: one warm-started IK per time step for the whole batch.
"""

from __future__ import annotations

from collections.abc import Iterator

import math
import sys
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..robot import TendonRobot
from ..robot.ik import solve_ik
from ..tasks.base import Task, resample_polyline

__all__ = ["DemonstratorConfig", "Recording", "ScriptedDemonstrator"]


@dataclass(frozen=True)
class DemonstratorConfig:
    """Variation parameters (SI units). See the module docstring."""

    level: float = 1.0
    drift_rms: float = 0.0025  # m
    drift_modes: int = 4
    tremor_rms: float = 0.00015  # m
    normal_rms: float = 0.0003  # m
    start_rms: float = 0.0015  # m
    speed_variation: float = 0.3  # relative
    duration: float = 10.0  # s, nominal
    n_pauses: tuple[int, int] = (0, 2)
    pause_s: tuple[float, float] = (0.2, 0.6)
    rate_hz: float = 20.0
    ik_tol: float = 1e-5  # m
    ik_max_iter: int = 30

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, source: str = "demonstrator") -> "DemonstratorConfig":
        d = dict(d or {})
        names = {f.name: f for f in fields(cls)}
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k not in names:
                raise ValueError(f"{source}: field 'demonstrator.{k}': unknown (allowed: {sorted(names)})")
            dflt = names[k].default
            if isinstance(dflt, tuple):
                if not isinstance(v, (list, tuple)) or len(v) != 2:
                    raise ValueError(f"{source}: field 'demonstrator.{k}': expected [low, high], got {v!r}")
                v = tuple(type(dflt[0])(x) for x in v)
                if v[0] > v[1] or v[0] < 0:
                    raise ValueError(f"{source}: field 'demonstrator.{k}': expected 0 <= low <= high, got {v!r}")
            else:
                try:
                    v = type(dflt)(v)
                except (TypeError, ValueError):
                    raise ValueError(f"{source}: field 'demonstrator.{k}': expected a number, got {v!r}") from None
                if not math.isfinite(v) or v < 0:
                    raise ValueError(f"{source}: field 'demonstrator.{k}': must be finite and >= 0, got {v!r}")
            kw[k] = v
        cfg = cls(**kw)
        if cfg.rate_hz <= 0 or cfg.duration <= 0:
            raise ValueError(f"{source}: field 'demonstrator.rate_hz'/'duration': must be positive")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass
class Recording:
    """One demonstration: ``t (T,)`` s, ``q (T, n_q)``, ``tip (T, 3)`` = FK(q) (m), the
    commanded ``target (T, 3)`` (m), IK ``error (T,)`` (m), the ``context (k,)`` and its seed."""

    t: Tensor
    q: Tensor
    tip: Tensor
    target: Tensor
    error: Tensor
    context: Tensor
    seed: int


class ScriptedDemonstrator:
    """Human-like scripted demonstrations for a task.

    Args:
        task: the task (ideal curve, environment).
        robot: the robot (default: the task's robot, float64).
        config: :class:`DemonstratorConfig` (default: the task config's ``demonstrator`` block).
    """

    def __init__(self, task: Task, robot: TendonRobot | None = None, config: DemonstratorConfig | None = None):
        self.task = task
        self.robot = robot if robot is not None else TendonRobot(task.robot)
        if config is None:
            config = DemonstratorConfig.from_dict(task.config.get("demonstrator"), task.name)
        self.config = config

    # ------------------------------------------------------------------ targets
    def targets(self, kappa: Tensor, seed: int) -> tuple[Tensor, Tensor]:
        """Time stamps ``(T,)`` (s) and commanded tip targets ``(T, 3)`` (m) for one context."""
        c = self.config
        lv = c.level
        g = torch.Generator().manual_seed(int(seed))
        R = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
        Nn = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
        surf = self.task.environment(kappa)
        ideal = resample_polyline(self.task.ideal_curve(kappa, 600), 600)  # uniform in arc length
        P = ideal.shape[0]
        x = torch.linspace(0, 1, P, dtype=torch.float64)  # arc-length fraction

        # timing: modulated progress rate and pauses
        T_move = c.duration * (0.8 + 0.4 * float(R(())))
        dt = 1.0 / c.rate_hz
        n_move = max(8, int(round(T_move / dt)))
        tau = torch.linspace(0, 1, n_move, dtype=torch.float64)
        rate = torch.ones_like(tau)
        if lv > 0 and c.speed_variation > 0:
            for k in (1, 2, 3):
                rate = rate + lv * c.speed_variation / k * torch.sin(2 * math.pi * k * tau + 2 * math.pi * float(R(())))
        rate = rate.clamp_min(0.15)
        prog = torch.cat((torch.zeros(1, dtype=torch.float64), torch.cumsum(0.5 * (rate[1:] + rate[:-1]), 0)))
        prog = prog / prog[-1]
        if lv > 0:
            lo, hi = c.n_pauses
            n_p = int(lo + int(float(R(())) * (hi - lo + 1))) if hi > lo else lo
            for _ in range(min(n_p, hi)):
                at = int(float(0.1 + 0.8 * R(())) * (len(prog) - 1))
                dur = c.pause_s[0] + (c.pause_s[1] - c.pause_s[0]) * float(R(()))
                hold = prog[at].expand(max(1, int(round(dur / dt))))
                prog = torch.cat((prog[:at], hold, prog[at:]))
        T = len(prog)
        t = torch.arange(T, dtype=torch.float64) * dt

        # spatial deviation (function of the arc-length fraction), in a local frame
        tang = torch.zeros_like(ideal)
        tang[1:-1] = ideal[2:] - ideal[:-2]
        tang[0], tang[-1] = ideal[1] - ideal[0], ideal[-1] - ideal[-2]
        tang = tang / torch.linalg.vector_norm(tang, dim=-1, keepdim=True).clamp_min(1e-12)
        _, nrm = surf.closest_point(ideal)
        lat = torch.linalg.cross(nrm, tang)
        lat = lat / torch.linalg.vector_norm(lat, dim=-1, keepdim=True).clamp_min(1e-12)

        def smooth(rms, modes):
            s = torch.zeros(P, dtype=torch.float64)
            amp = torch.tensor([1.0 / k for k in range(1, modes + 1)], dtype=torch.float64)
            amp = amp / torch.sqrt((amp ** 2).sum() / 2)  # RMS of the sum = 1
            for k in range(1, modes + 1):
                s = s + amp[k - 1] * torch.sin(2 * math.pi * k * x + 2 * math.pi * float(R(())))
            return rms * s

        dev = torch.zeros_like(ideal)
        if lv > 0:
            dev = (smooth(lv * c.drift_rms, c.drift_modes)[:, None] * lat
                   + smooth(0.3 * lv * c.drift_rms, c.drift_modes)[:, None] * tang)
            off = lv * c.start_rms * Nn(2) / math.sqrt(2)
            fade = torch.exp(-x / 0.1)[:, None]
            dev = dev + fade * (off[0] * lat[:1] + off[1] * tang[:1])
        # sample along the curve at the timed progress (linear interpolation in the fraction)
        f = prog * (P - 1)
        i0 = f.floor().long().clamp(0, P - 2)
        w = (f - i0)[:, None]
        lerp = lambda A: A[i0] * (1 - w) + A[i0 + 1] * w  # noqa: E731
        pts = lerp(ideal + dev)
        n_at = lerp(nrm)
        if lv > 0 and c.tremor_rms > 0:
            trem = torch.zeros(T, 3, dtype=torch.float64)
            for _ in range(3):
                hz = 8 + 4 * float(R(()))
                d = Nn(3)
                d = d / d.norm()
                trem = trem + torch.sin(2 * math.pi * hz * t + 2 * math.pi * float(R(())))[:, None] * d
            trem = trem - (trem * n_at).sum(-1, keepdim=True) * n_at  # tremor in the tangent plane
            pts = pts + lv * c.tremor_rms / math.sqrt(1.5) * trem  # three unit sinusoids: RMS sqrt(1.5)
        # back onto the surface, then the small normal deviation
        q_s, n_s = surf.closest_point(pts)
        normal_dev = torch.zeros(T, dtype=torch.float64)
        if lv > 0 and c.normal_rms > 0:
            ph = 2 * math.pi * float(R(()))
            normal_dev = lv * c.normal_rms * math.sqrt(2) * torch.sin(2 * math.pi * 2 * prog + ph)
        return t, q_s + normal_dev[:, None] * n_s

    # ------------------------------------------------------------------ demonstrations
    def demonstrate(self, contexts: Tensor, seeds: list[int], progress: bool = True) -> list[Recording]:
        """Demonstrations for contexts ``(B, k)`` (one seed each), tracked in parallel by IK."""
        return sorted(self.demonstrate_iter(contexts, seeds, progress), key=lambda r: seeds.index(r.seed))

    def demonstrate_iter(self, contexts: Tensor, seeds: list[int], progress: bool = True) -> Iterator[Recording]:
        """Like :meth:`demonstrate`, but yields each demonstration as soon as its own trace is
        finished (shorter ones first), so a caller can save it before the batch ends."""
        contexts = self.task.check_context(contexts)
        if contexts.ndim != 2 or len(seeds) != contexts.shape[0]:
            raise ValueError("contexts: expected (B, k) with one seed per context")
        robot, c = self.robot, self.config
        plans = [self.targets(k, s) for k, s in zip(contexts, seeds)]
        lengths = [len(p[0]) for p in plans]
        Tmax = max(lengths)
        X = torch.stack([torch.cat((p[1], p[1][-1:].expand(Tmax - len(p[1]), 3))) for p in plans])  # (B, Tmax, 3)
        X = X.to(robot.dtype)
        # the robot starts at rest (home) and is brought to the start point, with random restarts
        start = solve_ik(robot, X[:, 0], robot.home((X.shape[0],)), tol=c.ik_tol, restarts=16)
        q = start.q
        Q, TIP, ERR = [q], [start.tip], [start.error]

        def record(b: int) -> Recording:
            T = lengths[b]
            col = lambda L: torch.stack([x[b] for x in L[:T]]).double()  # noqa: E731
            return Recording(t=plans[b][0], q=col(Q), tip=col(TIP), target=X[b, :T].double(), error=col(ERR),
                             context=contexts[b], seed=int(seeds[b]))

        bar = tqdm(total=Tmax - 1, desc=f"demos {self.task.name} x{len(seeds)}", file=sys.stderr, leave=False,
                   disable=not progress)
        for i in range(1, Tmax):
            # a person moves continuously: local solve from the previous configuration only
            res = solve_ik(robot, X[:, i], q, tol=c.ik_tol, max_iter=c.ik_max_iter, restarts=0)
            lost = (res.error > 10 * c.ik_tol).nonzero()[:, 0]
            if lost.numel():  # stuck (a local minimum or a bound): search again, keep the better
                again = solve_ik(robot, X[lost, i], q[lost], tol=c.ik_tol, max_iter=c.ik_max_iter, restarts=8,
                                 seed=i)
                better = again.error < res.error[lost]
                sel = lost[better]
                for f in ("q", "tip", "error"):
                    getattr(res, f)[sel] = getattr(again, f)[better]
            q = res.q
            Q.append(q)
            TIP.append(res.tip)
            ERR.append(res.error)
            bar.update()
            for b in range(len(plans)):
                if lengths[b] == i + 1:
                    yield record(b)
        bar.close()
