"""The task interface shared by the figure-eight, double-sphere and pleural-anatomy tasks.

A task fixes a robot, a context vector ``κ`` (named fields, the constant ``1`` last, as in the
paper), a sampler of contexts, the environment surface for a context, and the task's *ideal
curve* for a context: a dense polyline of tip positions ``(P, 3)`` (m, robot base frame) that
a perfect demonstrator would trace. Demonstrations (:mod:`tdcr_torch.demos`) follow the ideal
curve with human-like variation.

Tasks are built from YAML (``configs/tasks/*.yaml``) by :func:`tdcr_torch.tasks.load_task`; every
numeric parameter has a default reproducing the paper's protocol. A task of the user's own is a
subclass in the user's module, named in the YAML by ``task: {class_path: ..., init_args: ...}``
(``docs/tasks.md``: what a subclass must implement and what it may).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

import torch
from torch import Tensor

from .geometry import Surface

__all__ = ["ContextField", "Protocol", "Task", "resample_polyline", "arc_length_samples", "polyline_length",
           "point_and_pair_fields", "sample_point_and_pair"]


@dataclass(frozen=True)
class ContextField:
    """One named block of the context vector: ``size`` numbers, uniform in ``[low, high]``
    per entry (informational for derived fields), in ``unit``."""

    name: str
    size: int
    unit: str
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()


@dataclass(frozen=True)
class Protocol:
    """The paper's experiment sizes for a task: training and test demonstrations and keyframes."""

    n_train: int
    n_test: int
    keyframes: int


def point_and_pair_fields(names: tuple[str, str], value_range: tuple[float, float]) -> list[ContextField]:
    """Context ``[p_ref (3), a, b, bias]``: a start point and two lengths uniform in
    ``value_range`` (m) — the eight's ``w, h`` and the spheres' ``r1, r2``."""
    lo, hi = value_range
    return [ContextField("p_ref", 3, "m"), ContextField(names[0], 1, "m", (lo,), (hi,)),
            ContextField(names[1], 1, "m", (lo,), (hi,)), ContextField("bias", 1, "1", (1.0,), (1.0,))]


def sample_point_and_pair(plane, size: tuple[float, float], value_range: tuple[float, float], n: int,
                          generator) -> Tensor:
    """``n`` contexts of :func:`point_and_pair_fields`: ``p_ref`` uniform on the ``size``
    rectangle of ``plane`` (a :class:`~tdcr_torch.tasks.geometry.Plane`), the pair uniform in
    ``value_range``. ``(n, 6)``."""
    u = torch.rand(n, 4, generator=generator, dtype=torch.float64)
    p = plane.rectangle_points(u[:, 0], u[:, 1], size)
    lo, hi = value_range
    return torch.cat((p, lo + (hi - lo) * u[:, 2:4], torch.ones(n, 1, dtype=torch.float64)), -1)


def polyline_length(p: Tensor) -> Tensor:
    """Arc length of polylines ``(..., P, 3)`` -> ``(...)``."""
    return torch.linalg.vector_norm(p[..., 1:, :] - p[..., :-1, :], dim=-1).sum(-1)


def arc_length_samples(p: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Where ``m`` points equally spaced in arc length fall on a polyline ``(P, 3)``: segment end
    indices ``i (m,)`` (into ``p``, ``1 ≤ i < P``) and weights ``w (m,)``, the point being
    ``p[i−1] + w (p[i] − p[i−1])``; the first and last points are ``p[0]`` and ``p[−1]`` exactly.
    Repeated points (pauses) add no length. Any quantity recorded with the polyline (the
    configurations of a demonstration) is sampled at the same places with ``i, w``."""
    if p.ndim != 2 or p.shape[-1] != 3 or p.shape[0] < 1:
        raise ValueError(f"polyline: expected shape (P, 3), got {tuple(p.shape)}")
    if m < 1:
        raise ValueError(f"m: must be >= 1, got {m}")
    if p.shape[0] == 1:
        return torch.zeros(m, dtype=torch.long), torch.zeros(m, dtype=p.dtype)
    seg = torch.linalg.vector_norm(p[1:] - p[:-1], dim=-1)
    s = torch.cat((torch.zeros(1, dtype=p.dtype), torch.cumsum(seg, 0)))
    if float(s[-1]) == 0.0:
        return torch.ones(m, dtype=torch.long), torch.zeros(m, dtype=p.dtype)
    t = torch.linspace(0, float(s[-1]), m, dtype=p.dtype)
    i = torch.searchsorted(s, t, right=True).clamp(1, len(s) - 1)
    s0, s1 = s[i - 1], s[i]
    w = torch.where(s1 > s0, (t - s0) / (s1 - s0).clamp_min(1e-300), torch.zeros_like(t)).clamp(0, 1)
    i[0], w[0] = 1, 0.0
    i[-1], w[-1] = len(s) - 1, 1.0
    return i, w


def resample_polyline(p: Tensor, m: int) -> Tensor:
    """``m`` points equally spaced in arc length along a polyline ``(P, 3)`` (first and last
    points kept) -> ``(m, 3)``. Repeated points (pauses) are handled: they add no length."""
    i, w = arc_length_samples(p, m)
    if p.shape[0] == 1:
        return p[:1].expand(m, 3).clone()
    out = p[i - 1] + w[:, None] * (p[i] - p[i - 1])
    out[0], out[-1] = p[0], p[-1]
    return out


def densify(x: Tensor, points: int, difference=None) -> Tensor:
    """``x (..., M, d)`` with ``points`` points put linearly in every segment: ``(..., (M − 1)
    (points + 1) + 1, d)``, the original rows every ``points + 1``-th. ``difference(b, a)``: the
    step from ``a`` to ``b`` (default ``b − a``; configurations: ``TendonRobot.q_difference``, β
    the shorter way round, the caller wrapping the result)."""
    if points == 0:
        return x
    w = torch.linspace(0, 1, points + 2, dtype=x.dtype, device=x.device)[:-1]  # (points + 1,)
    step = x[..., 1:, :] - x[..., :-1, :] if difference is None else difference(x[..., 1:, :], x[..., :-1, :])
    inner = (x[..., :-1, None, :] + w[:, None] * step[..., None, :]).flatten(-3, -2)
    return torch.cat((inner, x[..., -1:, :]), -2)


@dataclass
class Task:
    """Base class. Subclasses set the class attributes and implement the abstract methods.

    Attributes:
        name: registry name (``eight``, ``double_sphere``, ``pleural``).
        robot: robot file or shipped name the task uses.
        fields: the context layout (the trailing constant ``1`` is ``bias``).
        protocol: paper experiment sizes.
        closed: whether the ideal curve returns to its start.
        config: the plain-type configuration the task was built from (saved with datasets).
    """

    robot: str = "paper_plane"
    protocol: Protocol = Protocol(50, 50, 9)
    config: dict[str, Any] = field(default_factory=dict)

    name = "task"
    closed = False
    #: whether the task scripts an ideal curve (the demonstrator, the oracle floor); the scene task
    #: of recorded demonstrations has none
    has_ideal_curve = True
    #: the task's own config keys -> parser ``(value, source, field) -> dataclass argument``
    #: (:mod:`tdcr_torch.tasks.config`); the shared keys are ``task, robot, protocol, demonstrator``
    CONFIG_FIELDS: ClassVar[dict[str, Callable]] = {}

    # ------------------------------------------------------------------ config
    @classmethod
    def config_keys(cls) -> set[str]:
        """Every key a config of this task may have."""
        from .config import COMMON_KEYS

        return COMMON_KEYS | set(cls.CONFIG_FIELDS)

    @classmethod
    def config_arguments(cls, d: Mapping[str, Any], source: str, base_dir: Path | None) -> dict[str, Any]:
        """The dataclass arguments of a config mapping ``d`` (read from ``source``; relative paths
        are looked up beside it in ``base_dir``): the shared keys, then :attr:`CONFIG_FIELDS`. A
        one-line ``ValueError`` naming the field and the file for anything wrong. Subclasses with
        keys that need more than a parser (a mesh file) extend this."""
        from .config import fail

        unknown = set(d) - cls.config_keys()
        if unknown:
            raise fail(source, sorted(unknown)[0],
                       f"unknown for task {cls.name!r} (allowed: {sorted(cls.config_keys())})")
        kw: dict[str, Any] = {}
        if "robot" in d:
            if not isinstance(d["robot"], str):
                raise fail(source, "robot", "expected a robot name or file path")
            kw["robot"] = d["robot"]
        if "protocol" in d:
            p = d["protocol"]
            if not isinstance(p, Mapping) or set(p) - {"n_train", "n_test", "keyframes"}:
                raise fail(source, "protocol", "expected {n_train, n_test, keyframes}")
            dflt = cls.__dataclass_fields__["protocol"].default
            vals = {}
            for k in ("n_train", "n_test", "keyframes"):
                v = p.get(k, getattr(dflt, k))
                low = 2 if k == "keyframes" else 0
                if isinstance(v, bool) or not isinstance(v, int) or v < low:
                    raise fail(source, f"protocol.{k}", f"expected an integer >= {low}, got {v!r}")
                vals[k] = v
            kw["protocol"] = Protocol(**vals)
        for k, parse in cls.CONFIG_FIELDS.items():
            if d.get(k) is not None:  # null keeps the default (pleural start_point: chosen automatically)
                kw[k] = parse(d[k], source, k)
        return kw

    @classmethod
    def from_config(cls, d: Mapping[str, Any], source: str = "<task config>", base_dir: Path | None = None) -> "Task":
        """The task of a config mapping in the ``configs/tasks`` schema (see
        :meth:`config_arguments`); ``task.config`` keeps the mapping (saved with datasets)."""
        task = cls(**cls.config_arguments(d, source, base_dir))
        task.config = dict(d)
        return task

    # ------------------------------------------------------------------ metric
    def metric(self, train_contexts: Tensor | None = None, train_keyframes: Tensor | None = None):
        """The paper's score of this task (:class:`tdcr_torch.evaluation.metrics.Metric`): the
        discrete Fréchet distance of the executed tips to the held-out demonstration's keyframes,
        with the ideal curve's keyframes as the oracle floor. ``train_contexts (n, k)`` and
        ``train_keyframes (n, M, 3)`` are the training demonstrations, for a metric that is
        defined by them (the eight's reference displacement)."""
        from ..evaluation.metrics import KeyframeFrechet

        return KeyframeFrechet(self, train_contexts, train_keyframes)

    # ------------------------------------------------------------------ context
    @property
    def fields(self) -> list[ContextField]:
        raise NotImplementedError

    @property
    def context_names(self) -> list[str]:
        """Flat names of the context entries, e.g. ``p_ref.x, p_ref.y, p_ref.z, w, h, bias``."""
        out = []
        for f in self.fields:
            out += [f.name] if f.size == 1 else [f"{f.name}.{'xyz'[i] if f.size == 3 else i}" for i in range(f.size)]
        return out

    @property
    def context_dim(self) -> int:
        return sum(f.size for f in self.fields)

    def check_context(self, kappa, name: str = "context") -> Tensor:
        """Validate ``(..., k)`` contexts (length, finiteness, bias = 1); float64 tensor."""
        k = torch.as_tensor(kappa, dtype=torch.float64)
        if k.ndim == 0 or k.shape[-1] != self.context_dim:
            raise ValueError(
                f"{name}: task {self.name!r} expects {self.context_dim} numbers {self.context_names}, got shape "
                f"{tuple(k.shape)}")
        if not bool(torch.isfinite(k).all()):
            raise ValueError(f"{name}: contains NaN or inf")
        if not bool((k[..., -1] == 1).all()):
            raise ValueError(f"{name}: the last entry (bias) must be 1")
        return k

    def context_dict(self, kappa: Tensor) -> dict[str, Any]:
        """Named fields of one context ``(k,)`` as plain floats/lists."""
        k = self.check_context(kappa)
        if k.ndim != 1:
            raise ValueError("context: expected a single context (k,)")
        out, i = {}, 0
        for f in self.fields:
            v = k[i:i + f.size].tolist()
            out[f.name] = v[0] if f.size == 1 else v
            i += f.size
        return out

    def sample_contexts(self, n: int, generator: torch.Generator) -> Tensor:
        """``n`` contexts ``(n, k)`` drawn from the task's distribution."""
        raise NotImplementedError

    # ------------------------------------------------------------------ geometry
    def environment(self, kappa: Tensor) -> Surface:
        """The surface the curve lies on for one context ``(k,)``."""
        raise NotImplementedError

    def ideal_curve(self, kappa: Tensor, n_points: int = 400) -> Tensor:
        """Dense ideal tip curve ``(n_points, 3)`` (m) for one context ``(k,)``, starting at
        ``p_ref``."""
        raise NotImplementedError

    def tangent_frame(self, kappa: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(p_ref, e1, e2, n)``, each ``(3,)``: the start point, two unit tangent axes of the
        surface there (the task's "width" and "height" directions) and the unit normal towards
        the robot. A demonstrator's figural style (scale, aspect, tilt) acts in this frame."""
        raise NotImplementedError

    def workspace_center(self) -> Tensor:
        """``(3,)`` m: the centre of the region the task's contexts use, where a teleoperation
        device's workspace is centred (its mapping error grows away from it)."""
        raise NotImplementedError

    def via_fractions(self, kappa: Tensor) -> Tensor:
        """Arc-length fractions ``(V,)`` in ``(0, 1)`` of the ideal curve's via-points (corners a
        person stops at, e.g. a diamond's vertices); empty for a smooth curve. The start and
        end are always via-points and are not listed."""
        return torch.zeros(0, dtype=torch.float64)

    def start(self, kappa: Tensor) -> Tensor:
        """Start point ``p_ref (3,)`` of a context."""
        return self.check_context(kappa)[..., :3]

    def context_from_scan(self, points: Tensor, start: Tensor | None = None) -> tuple[Tensor, float]:
        """κ ``(k,)`` read from scanned points ``(N, 3)`` (m, robot frame) of the environment
        (:mod:`.scan`), with the start point ``start (3,)`` where the scan does not fix it, and
        the fit's RMS residual (m). One-line ``ValueError`` where the fit is poor; tasks whose
        context says nothing about the environment refuse."""
        raise ValueError(f"--scan: task {self.name!r} does not read its context from a scan")

    def recorded_context(self, kappa: Tensor, first: Tensor) -> Tensor:
        """The authors' context variant: ``kappa (..., k)`` with its start ``p_ref`` replaced by
        the demonstration's recorded first keyframe ``first (..., 3)`` (m; their
        ``obs[:3] = e_v[i*round_num]``). Tasks whose context does not begin with the start
        override this."""
        k = self.check_context(kappa).clone()
        k[..., :3] = first.to(k)
        return k

    def to_reference(self, kappa: Tensor, p: Tensor) -> Tensor:
        """Map points ``(..., P, 3)`` of a demonstration under ``kappa`` into the task's
        reference frame (the identity unless a task defines a normalization)."""
        return p

    def describe(self) -> dict[str, Any]:
        """Plain-type description saved with datasets and shown by ``tdcr demos show``."""
        return {"task": self.name, "robot": self.robot, "context_names": self.context_names,
                "protocol": {"n_train": self.protocol.n_train, "n_test": self.protocol.n_test,
                             "keyframes": self.protocol.keyframes},
                "config": self.config}
