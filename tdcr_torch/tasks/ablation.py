"""An ablation line on the pleural wall whose location and orientation are the context (paper_pleural
robot, with insertion and base rotation): the task where the context acts nonlinearly.

A surgeon ablates (or marks) a straight line of fixed length on the inside of the pleural space,
starting at a chosen point and heading in a chosen direction. Context ``κ = [p_ref (3), θ, 1]``:
``p_ref`` is the line's start on the wall, drawn uniformly from a ``location_spread`` square
(m, along the wall's tangent axes at the nominal start) about the nominal start and projected
onto the wall, so the starts spread over several centimetres of the wall's curvature; ``θ``
(rad) is the line's heading in the wall's tangent plane at ``p_ref``, uniform in ``theta_range``
(default the full circle), measured from ``e1`` (the robot's +z projected onto the tangent plane)
towards ``e2 = n × e1``.

The ideal curve is marched on the surface like a pen (:meth:`~.geometry.Surface.march`): from
``p_ref`` along ``cos θ e1 + sin θ e2`` for ``length`` m in 0.25 mm steps. Its keyframes are
``p_ref + t L (cos θ e1 + sin θ e2)`` bent onto the wall: trigonometric in θ and curved with the
wall, so an affine map of κ cannot follow them (``tests/test_tasks.py`` checks the affine
residual against the demonstrations' own spread; the experiments report it:
``tdcr experiments nonlinear``).

The anatomy (the stand-in, or a mesh file with ``mesh``, ``mesh_scale``, ``mesh_transform``) is
read as for :class:`~.pleural.PleuralTask`, at its own scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import config
from .base import ContextField, Protocol
from .pleural import PleuralTask

__all__ = ["AblationTask"]

DEFAULT_START = (0.0692, 0.0, 0.0586)  # the pleural task's nominal start on the stand-in's +x wall (m)


def _theta_range(v, src, fld):
    lo, hi = config.vector(v, 2, src, fld)
    if not lo < hi or hi - lo > 2 * math.pi + 1e-12:
        raise config.fail(src, fld, f"expected low < high within one turn (rad), got {v!r}")
    return lo, hi


def _positive(v, src, fld):
    x = config.number(v, src, fld)
    if x <= 0:
        raise config.fail(src, fld, f"expected a positive length (m), got {v!r}")
    return x


@dataclass
class AblationTask(PleuralTask):
    robot: str = "paper_pleural"
    protocol: Protocol = Protocol(40, 20, 9)
    location_spread: tuple[float, float] = (0.03, 0.03)  # the start square along e1, e2 (m)
    theta_range: tuple[float, float] = (-math.pi, math.pi)  # the heading θ (rad)
    length: float = 0.03  # the line's length (m)

    name = "ablation"
    closed = False
    CONFIG_FIELDS = {"start_point": config.vec3, "location_spread": config.sizes, "theta_range": _theta_range,
                     "length": _positive}

    @property
    def fields(self):
        lo, hi = self.theta_range
        return [ContextField("p_ref", 3, "m"), ContextField("theta", 1, "rad", (lo,), (hi,)),
                ContextField("bias", 1, "1", (1.0,), (1.0,))]

    def environment(self, kappa):
        self.check_context(kappa)
        return self.mesh

    def context_from_scan(self, points, start=None):
        raise ValueError("--scan: the ablation line's context (its start and heading) is chosen by the surgeon, "
                         "not read from a scan")

    def _direction(self, k):
        p, n, e1, e2 = self._frame(self.mesh, k[:3])
        th = float(k[3])
        return p, math.cos(th) * e1 + math.sin(th) * e2

    def sample_contexts(self, n, generator):
        u = torch.rand(n, 3, generator=generator, dtype=torch.float64)
        p0 = self.nominal_start()
        _, _, e1, e2 = self._frame(self.mesh, p0)
        (a, b), (lo, hi) = self.location_spread, self.theta_range
        off = (u[:, :1] - 0.5) * a * e1 + (u[:, 1:2] - 0.5) * b * e2
        seed = p0.expand(n, 3)
        p = self.mesh.project_near(seed + off, seed, 1.25 * float(off.norm(dim=-1).max()) + 1e-3)[0]
        theta = lo + (hi - lo) * u[:, 2:3]
        return torch.cat((p, theta, torch.ones(n, 1, dtype=torch.float64)), -1)

    def _line(self, k):
        key = tuple(k.tolist())
        if key not in self._curves:
            p, d = self._direction(k)
            line, _ = self.mesh.march(p, d[None], torch.tensor([self.length], dtype=torch.float64), 2.5e-4)
            line[0] = p
            if len(self._curves) > 256:
                self._curves.clear()
            self._curves[key] = (line, torch.zeros(0, dtype=torch.float64))
        return self._curves[key]

    def via_fractions(self, kappa):
        return torch.zeros(0, dtype=torch.float64)

    def ideal_curve(self, kappa, n_points=400):
        from .base import resample_polyline

        k = self.check_context(kappa)
        dense, _ = self._line(k)
        chord = resample_polyline(dense, n_points)
        curve = self.mesh.project_near(chord, chord, 1e-3)[0]
        curve[0], curve[-1] = dense[0], dense[-1]
        return curve

    def start_probes(self, p, e1, e2):
        """Where a nominal start must reach to be usable: the line's far ends in eight headings."""
        th = torch.arange(8, dtype=torch.float64) * (math.pi / 4)
        return p + self.length * (torch.cos(th)[:, None] * e1 + torch.sin(th)[:, None] * e2)
