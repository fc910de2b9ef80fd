"""A curve over two stacked, touching spheres (paper_plane robot).

Context ``κ = [p_ref (3), r1, r2, 1]``: radii ``r1, r2 ~ U(0.01, 0.03) m``; ``p_ref`` is drawn
from a ``0.04 m × 0.04 m`` patch (on the task's facing plane) and is where the curve starts on
sphere 1. Sphere 2 sits on top of sphere 1 along the task's vertical axis ``h`` and touches it.

With ``n`` the facing direction (towards the robot), ``e`` the horizontal axis and
``dir(el, az) = cos el (cos az n + sin az e) + sin el h``, the ideal curve is

* on sphere 1 (centre ``c1 = p_ref − r1 dir(el0, 0)``, ``el0 = 45°``):
  ``el = el0 + (90° − el0) u``, ``az = −50° sin(πu)``, from ``p_ref`` sideways and up over
  sphere 1 to the contact point;
* on sphere 2 (centre ``c2 = c1 + (r1 + r2) h``): ``el = −90° + (90° + el1) u``,
  ``az = az1 u`` (``el1 = −15°``, ``az1 = 90°``), from the contact point spiralling round to
  the side of sphere 2,

each half sampled in proportion to its radius. Both halves lie exactly on their spheres (a
surface curve through the single contact point).

Placement: the paper_plane robot's reachable set is a shell about 0.04 m thick, and touching
spheres force the curve through the contact point, ``r1 cos el0`` behind ``p_ref``. The shape
angles above and the patch were chosen (by an IK search over placements) so that every corner
of the context box — radii at 0.01/0.03 m, ``p_ref`` at the patch corners — is reached along
the whole curve (``tests/test_tasks.py``), and (issue 19) so that the robot can do it with its
body out of both spheres: in the first layout (the stacking axis ``h`` in the plane of the base
axis) the last 2–3.5 cm of the body came down through sphere 2, which sat across the body's
approach, at every context (the best of 40 IK solutions per point still 3–10 mm deep). Turning
the patch by −66° about its facing normal puts the stacking axis across the approach, so that
at the contact point the body can come in along the gap between the spheres; the best
configuration then clears both spheres along the whole curve at every corner of the context box
(by ≥ 0.2 mm; ``reports/README.md``, deviations). The robot's base frame is the user's: this is
the same scene with the robot mounted rolled about its approach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import config
from .base import Protocol, Task, point_and_pair_fields, polyline_length, sample_point_and_pair
from .geometry import Plane, Sphere, SphereUnion

__all__ = ["DoubleSphereTask"]


def _default_patch() -> dict:
    """The layout: the issue-10 patch (origin ``[0.11069, 0, 0.09954]``, width ``−y``, height
    ``[−cos 0.9, 0, sin 0.9]``) turned by −66° about its facing normal and moved 7.5 mm along the
    new width and −12.5 mm along the new height (see the module docstring)."""
    a, psi = 0.9, math.radians(-66.0)
    w0 = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    h0 = torch.tensor([-math.cos(a), 0.0, math.sin(a)], dtype=torch.float64)
    h = math.cos(psi) * h0 + math.sin(psi) * w0
    w = math.cos(psi) * w0 - math.sin(psi) * h0
    o = torch.tensor([0.11069, 0.0, 0.09954], dtype=torch.float64) + 0.0075 * w - 0.0125 * h
    return dict(origin=o.tolist(), width=w.tolist(), height=h.tolist())


DEFAULT_PATCH = _default_patch()


@dataclass
class DoubleSphereTask(Task):
    robot: str = "paper_plane"
    protocol: Protocol = Protocol(20, 10, 5)
    patch: Plane = None
    patch_size: tuple[float, float] = (0.04, 0.04)
    radius_range: tuple[float, float] = (0.01, 0.03)
    start_elevation: float = 45.0  # deg, el0
    sweep_azimuth: float = 50.0  # deg, sideways sweep on sphere 1
    end_elevation: float = -15.0  # deg, el1
    end_azimuth: float = 90.0  # deg, where the curve ends round sphere 2

    name = "double_sphere"
    CONFIG_FIELDS = {"patch": config.plane, "patch_size": config.sizes, "radius_range": config.value_range,
                     "start_elevation": config.number, "sweep_azimuth": config.number, "end_elevation": config.number,
                     "end_azimuth": config.number}
    closed = False

    def __post_init__(self):
        if self.patch is None:
            self.patch = Plane(**DEFAULT_PATCH)

    @property
    def fields(self):
        return point_and_pair_fields(("r1", "r2"), self.radius_range)

    def sample_contexts(self, n, generator):
        return sample_point_and_pair(self.patch, self.patch_size, self.radius_range, n, generator)

    # frame: n towards the robot (patch normal), e horizontal (patch width), h vertical
    def _dir(self, el, az):
        P = self.patch
        return (torch.cos(el) * torch.cos(az))[..., None] * P.normal + (torch.cos(el) * torch.sin(az))[..., None] * P.width \
            + torch.sin(el)[..., None] * P.height

    def spheres(self, kappa) -> tuple[Sphere, Sphere]:
        k = self.check_context(kappa)
        r1, r2 = float(k[3]), float(k[4])
        if r1 <= 0 or r2 <= 0:
            raise ValueError("context: radii r1, r2 must be positive")
        el0 = torch.tensor(math.radians(self.start_elevation), dtype=torch.float64)
        c1 = k[:3] - r1 * self._dir(el0, torch.zeros((), dtype=torch.float64))
        c2 = c1 + (r1 + r2) * self.patch.height
        return Sphere(c1, r1), Sphere(c2, r2)

    def environment(self, kappa):
        return SphereUnion(list(self.spheres(kappa)))

    def context_from_scan(self, points, start=None):
        """The two radii and the start read from a scan of the spheres
        (:func:`~.scan.fit_stacked_spheres` along the task's vertical axis): ``p_ref = c1 +
        r1 dir(el0, 0)``, which must lie on the task's patch plane (within 2 mm)."""
        from .scan import MAX_RESIDUAL_M, fit_stacked_spheres

        if start is not None:
            raise ValueError("--start: the double sphere's start is read from the scan (sphere 1's centre and radius)")
        c1, r1, r2, res = fit_stacked_spheres(points, self.patch.height)
        lo, hi = self.radius_range
        for name, r in (("r1", r1), ("r2", r2)):
            if not 0.5 * lo <= r <= 2 * hi:
                raise ValueError(f"--scan: the fitted {name} = {1e3 * r:.1f} mm is outside {1e3 * 0.5 * lo:g}–"
                                 f"{1e3 * 2 * hi:g} mm: the scan does not resolve both spheres")
        if res > MAX_RESIDUAL_M:
            raise ValueError(f"--scan: two touching spheres do not fit the scan (RMS residual {1e3 * res:.2f} mm, more "
                             f"than {1e3 * MAX_RESIDUAL_M:g} mm)")
        el0 = torch.tensor(math.radians(self.start_elevation), dtype=torch.float64)
        p = c1 + r1 * self._dir(el0, torch.zeros((), dtype=torch.float64))
        off = float(self.patch.distance(p[None])[0])
        if off > 2e-3:
            raise ValueError(f"--scan: the scanned spheres' start lies {1e3 * off:.1f} mm off the task's patch plane "
                             "(more than 2 mm): not this task's layout")
        return torch.cat((p, torch.tensor([r1, r2, 1.0], dtype=torch.float64))), res

    def workspace_center(self):
        return self.patch.origin.clone()

    def tangent_frame(self, kappa):
        k = self.check_context(kappa)
        s1, _ = self.spheres(k)
        n = (k[:3] - s1.center) / s1.radius
        e1 = self.patch.width.clone()
        e2 = self.patch.height - (self.patch.height @ n) * n
        return k[:3], e1, e2 / e2.norm(), n

    def via_fractions(self, kappa):
        """The contact point, where the curve turns from sphere 1 onto sphere 2."""
        c = self.ideal_curve(kappa, 400)
        s1, _ = self.spheres(kappa)
        n1 = max(2, int(round(400 * s1.radius / (s1.radius + self.spheres(kappa)[1].radius))))
        return (polyline_length(c[:n1]) / polyline_length(c)).reshape(1)

    def ideal_curve(self, kappa, n_points=400):
        s1, s2 = self.spheres(kappa)
        n1 = max(2, int(round(n_points * s1.radius / (s1.radius + s2.radius))))
        n2 = n_points - n1 + 1
        el0, el1 = math.radians(self.start_elevation), math.radians(self.end_elevation)
        azm, az1 = math.radians(self.sweep_azimuth), math.radians(self.end_azimuth)
        u1 = torch.linspace(0, 1, n1, dtype=torch.float64)
        u2 = torch.linspace(0, 1, n2, dtype=torch.float64)[1:]
        p1 = s1.center + s1.radius * self._dir(el0 + (math.pi / 2 - el0) * u1, -azm * torch.sin(math.pi * u1))
        p2 = s2.center + s2.radius * self._dir(-math.pi / 2 + (math.pi / 2 + el1) * u2, az1 * u2)
        return torch.cat((p1, p2), 0)
