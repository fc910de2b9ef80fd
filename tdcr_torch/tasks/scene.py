"""A scene task for recorded demonstrations, defined in YAML alone (issue 23): a robot, an
environment, how the context places it, the context fields and the protocol, and no ideal curve.

Real demonstrations come from a person at a device, with nothing to script: ``tdcr demos
generate`` refuses a scene in one line, ``tdcr teleop`` records it (drawing the placed environment
per context), and ``fit``/``test``/``plan``/``evaluate`` work as for any task; ``evaluate``
scores against the held-out recordings (no oracle floor, and its JSON says so).

.. code-block:: yaml

    task: scene
    robot: paper_plane
    protocol: {n_train: 20, n_test: 5, keyframes: 9}
    environment:                     # one of: mesh (+ mesh_scale, mesh_transform), plane, spheres
      spheres: [{center: [0.09, -0.01, 0.09], radius: 0.02}]
    fields:                          # the context, in order (the constant bias is appended)
      - {name: p_ref, size: 3, unit: m, low: [0.07, -0.02, 0.09], high: [0.08, 0.0, 0.1]}
      - {name: offset, size: 3, unit: m, low: [-0.003, -0.003, -0.003], high: [0.003, 0.003, 0.003]}
      - {name: s, size: 1, unit: "1", low: [0.9], high: [1.1]}
    placement: {translate: offset, scale: s, about: [0.09, -0.01, 0.09]}   # x -> about + s (x - about) + offset
    start: p_ref                     # the start point (drawn in its box, then projected onto the scene)

The environment is placed per context by :meth:`~.geometry.Surface.placed`; the start field's
sample is projected onto the placed environment, so a context's start lies on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch

from . import config
from .base import ContextField, Protocol, Task
from .geometry import Sphere, SphereUnion, Surface

__all__ = ["SceneTask"]


def _fields(v, src, fld) -> tuple[ContextField, ...]:
    if not isinstance(v, (list, tuple)) or not v:
        raise config.fail(src, fld, "expected a list of {name, size, unit, low, high}")
    out, names = [], set()
    for i, f in enumerate(v):
        where = f"{fld}[{i}]"
        if not isinstance(f, Mapping) or set(f) - {"name", "size", "unit", "low", "high"} or "name" not in f:
            raise config.fail(src, where, "expected {name, size, unit, low, high}")
        name = f["name"]
        if not isinstance(name, str) or not name.isidentifier() or name == "bias" or name in names:
            raise config.fail(src, f"{where}.name", f"expected a new identifier other than 'bias', got {name!r}")
        names.add(name)
        size = f.get("size", 1)
        if size not in (1, 3):
            raise config.fail(src, f"{where}.size", f"expected 1 or 3, got {size!r}")
        lo = config.vector(f.get("low"), size, src, f"{where}.low")
        hi = config.vector(f.get("high"), size, src, f"{where}.high")
        if any(a > b for a, b in zip(lo, hi)):
            raise config.fail(src, f"{where}.high", "expected low <= high per entry")
        out.append(ContextField(name, size, str(f.get("unit", "")), lo, hi))
    return tuple(out)


@dataclass
class SceneTask(Task):
    robot: str = "paper_plane"
    protocol: Protocol = Protocol(20, 5, 9)
    surface: Surface = None  # the environment before placement (m, robot frame)
    context_fields: tuple = ()
    translate: str | None = None  # the size-3 field that moves the environment
    scale: str | None = None  # the size-1 field that scales it about ``about``
    about: tuple = (0.0, 0.0, 0.0)
    start_field: str = "p_ref"

    name = "scene"
    has_ideal_curve = False
    CONFIG_FIELDS = {"fields": _fields}
    EXTRA_KEYS = ("environment", "placement", "start")

    @classmethod
    def config_keys(cls):
        return super().config_keys() | set(cls.EXTRA_KEYS)

    @classmethod
    def config_arguments(cls, d, source, base_dir):
        """The shared keys, ``fields``, and ``environment`` (a mesh file relative to the config's
        folder, a plane, or spheres), ``placement`` and ``start`` checked against the fields."""
        kw = super().config_arguments(d, source, base_dir)
        if "fields" not in kw:
            raise config.fail(source, "fields", "a scene needs its context fields")
        kw["context_fields"] = kw.pop("fields")
        sizes = {f.name: f.size for f in kw["context_fields"]}
        kw["surface"] = _environment(d.get("environment"), source, base_dir)
        pl = d.get("placement") or {}
        if not isinstance(pl, Mapping) or set(pl) - {"translate", "scale", "about"}:
            raise config.fail(source, "placement", "expected {translate: field, scale: field, about: [x, y, z]}")
        for key, size in (("translate", 3), ("scale", 1)):
            if pl.get(key) is not None:
                if sizes.get(pl[key]) != size:
                    raise config.fail(source, f"placement.{key}", f"expected the name of a size-{size} field, "
                                      f"got {pl[key]!r}")
                kw[key] = pl[key]
        if pl.get("about") is not None:
            kw["about"] = config.vec3(pl["about"], source, "placement.about")
        start = d.get("start", "p_ref")
        if sizes.get(start) != 3:
            raise config.fail(source, "start", f"expected the name of a size-3 field (the start point), got {start!r}")
        kw["start_field"] = start
        return kw

    # ------------------------------------------------------------------ context
    @property
    def fields(self):
        return [*self.context_fields, ContextField("bias", 1, "1", (1.0,), (1.0,))]

    def _slice(self, name: str) -> slice:
        i = 0
        for f in self.context_fields:
            if f.name == name:
                return slice(i, i + f.size)
            i += f.size
        raise KeyError(name)

    def sample_contexts(self, n, generator):
        lo = torch.tensor([x for f in self.context_fields for x in f.low], dtype=torch.float64)
        hi = torch.tensor([x for f in self.context_fields for x in f.high], dtype=torch.float64)
        k = lo + (hi - lo) * torch.rand(n, len(lo), generator=generator, dtype=torch.float64)
        k = torch.cat((k, torch.ones(n, 1, dtype=torch.float64)), -1)
        sl = self._slice(self.start_field)
        for i in range(n):  # the start onto the placed scene
            k[i, sl] = self.environment(k[i]).project(k[i, sl][None])[0]
        return k

    def start(self, kappa):
        return self.check_context(kappa)[..., self._slice(self.start_field)]

    def recorded_context(self, kappa, first):
        k = self.check_context(kappa).clone()
        k[..., self._slice(self.start_field)] = first.to(k)
        return k

    # ------------------------------------------------------------------ geometry
    def environment(self, kappa):
        k = self.check_context(kappa)
        s = float(k[self._slice(self.scale)][0]) if self.scale else 1.0
        t = k[self._slice(self.translate)] if self.translate else torch.zeros(3, dtype=torch.float64)
        if not s > 0:
            raise ValueError(f"context: scene scale {self.scale!r} must be positive, got {s}")
        return self.surface.placed(s, t, self.about)

    def ideal_curve(self, kappa, n_points=400):
        raise ValueError(f"task {self.name!r}: a scene of recorded demonstrations has no ideal curve")

    def tangent_frame(self, kappa):
        raise ValueError(f"task {self.name!r}: a scene has no scripted frame (no demonstrator)")

    def workspace_center(self):
        f = next(f for f in self.context_fields if f.name == self.start_field)
        return 0.5 * (torch.tensor(f.low, dtype=torch.float64) + torch.tensor(f.high, dtype=torch.float64))


def _environment(v, src, base_dir) -> Surface:
    """The scene's surface from its ``environment`` mapping: ``mesh`` (with ``mesh_scale``,
    ``mesh_transform``), ``plane`` or ``spheres``."""
    kinds = {"mesh", "plane", "spheres"}
    if not isinstance(v, Mapping) or len(set(v) & kinds) != 1 or set(v) - kinds - {"mesh_scale", "mesh_transform"}:
        raise config.fail(src, "environment", "expected one of {mesh: FILE (mesh_scale, mesh_transform)}, "
                          "{plane: {origin, width, height}}, {spheres: [{center, radius}, ...]}")
    if "mesh" in v:
        scale = config.number(v.get("mesh_scale", 1.0), src, "environment.mesh_scale")
        try:
            return config.mesh_file(v["mesh"], scale, v.get("mesh_transform"), base_dir)
        except ValueError as e:
            raise ValueError(f"{src}: field 'environment.mesh': {e}") from None
    if "plane" in v:
        return config.plane(v["plane"], src, "environment.plane")
    sp = v["spheres"]
    if not isinstance(sp, (list, tuple)) or not sp:
        raise config.fail(src, "environment.spheres", "expected a list of {center, radius}")
    out = []
    for i, s in enumerate(sp):
        if not isinstance(s, Mapping) or set(s) != {"center", "radius"}:
            raise config.fail(src, f"environment.spheres[{i}]", "expected {center: [x, y, z], radius: r}")
        r = config.number(s["radius"], src, f"environment.spheres[{i}].radius")
        if r <= 0:
            raise config.fail(src, f"environment.spheres[{i}].radius", f"expected a positive radius (m), got {r}")
        out.append(Sphere(config.vec3(s["center"], src, f"environment.spheres[{i}].center"), r))
    return SphereUnion(out)
