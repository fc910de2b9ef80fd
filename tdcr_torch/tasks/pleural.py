"""A diamond on the interior surface of a pleural space (paper_pleural robot, with insertion and
base rotation).

Context ``κ = [p_ref (3), s, 1]``: ``s ~ U(0.5, 1.5)`` scales the anatomy about the robot's
entry point (the base frame origin); ``p_ref`` is the nominal start point (scaled by ``s``)
perturbed by ``U(−0.01, 0.01) m`` per axis and projected onto the scaled surface. (A given
nominal start is snapped onto the surface first.)

The ideal curve is a diamond in the wall's tangent plane at ``p_ref`` brought onto the surface:
with ``n`` the inward (smooth) normal at ``p_ref``, ``e1`` the robot's +z projected onto the
tangent plane and ``e2 = n × e1``, the vertices are ``p_ref``, ``p_ref + a e1 + b e2``,
``p_ref + 2a e1``, ``p_ref + a e1 − b e2`` (``a, b`` = half-diagonals × ``s``), traced once round
and then back the same way to ``p_ref``. It is drawn on the surface like a pen
(:meth:`~tdcr_torch.tasks.geometry.Surface.march`): the first three edges, ``√(a² + b²)`` m
long, are marched in 0.25 mm × ``s`` steps along their tangent-plane directions, each step
projected near the previous point, and the last edge marches back to ``p_ref`` (a closed figure
on a curved surface does not close by itself). The curve is continuous on any anatomy (a global closest-point projection of the planar
diamond jumps where two parts of a lumpy surface are nearly equidistant, and at concave creases
of a triangle mesh), and the same mesh in other units or another frame (``mesh_scale``,
``mesh_transform``) gives the same curve.

The anatomy is the project's deterministic stand-in (:mod:`tdcr_torch.tasks.anatomy`) unless a
mesh file is given (``mesh``, ``mesh_scale``, ``mesh_transform``). Without a ``start``, the task
picks a reachable nominal start on the surface itself (:meth:`PleuralTask.choose_start`).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import torch

from .anatomy import default_pleural_mesh
from . import config
from .base import ContextField, Protocol, Task, polyline_length, resample_polyline
from .geometry import TriangleMesh

__all__ = ["PleuralTask"]

DEFAULT_START = (0.0692, 0.0, 0.0586)  # on the stand-in's +x wall (m, at s = 1), reachable for s in [0.5, 1.5]


@dataclass
class PleuralTask(Task):
    robot: str = "paper_pleural"
    protocol: Protocol = Protocol(20, 10, 9)
    mesh: TriangleMesh = None
    start_point: tuple[float, float, float] | None = None
    scale_range: tuple[float, float] = (0.5, 1.5)
    start_noise: float = 0.01  # m, per axis
    half_diagonals: tuple[float, float] = (0.015, 0.012)  # a (along e1), b (along e2) at s = 1 (m)

    name = "pleural"
    CONFIG_FIELDS = {"start_point": config.vec3, "scale_range": config.value_range, "start_noise": config.number,
                     "half_diagonals": config.sizes}
    MESH_KEYS = ("mesh", "mesh_scale", "mesh_transform")  # parsed together: the mesh file, its units and frame

    @classmethod
    def config_keys(cls):
        return super().config_keys() | set(cls.MESH_KEYS)

    @classmethod
    def config_arguments(cls, d, source, base_dir):
        """The shared and :attr:`CONFIG_FIELDS` arguments, and the anatomy: ``mesh`` (a file,
        relative to the config's folder when not found as given), ``mesh_scale`` (its units in m)
        and ``mesh_transform`` (its frame), or the stand-in anatomy."""
        kw = super().config_arguments(d, source, base_dir)
        if d.get("mesh") is not None:
            scale = config.number(d.get("mesh_scale", 1.0), source, "mesh_scale")
            try:
                kw["mesh"] = config.mesh_file(d["mesh"], scale, d.get("mesh_transform"), base_dir)
            except ValueError as e:
                raise ValueError(f"{source}: {e}") from None
        elif d.get("mesh_scale") not in (None, 1, 1.0) or d.get("mesh_transform") is not None:
            raise config.fail(source, "mesh", "mesh_scale/mesh_transform given without a mesh file")
        return kw
    closed = True

    def __post_init__(self):
        if self.mesh is None:
            self.mesh = default_pleural_mesh()
            if self.start_point is None:
                self.start_point = DEFAULT_START
        self._scaled: dict[float, TriangleMesh] = {}
        self._curves: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        if self.start_point is not None:  # a given start is snapped onto the surface
            p = torch.tensor(self.start_point, dtype=torch.float64)[None]
            self.start_point = tuple(self.mesh.project(p)[0].tolist())

    @property
    def fields(self):
        lo, hi = self.scale_range
        return [ContextField("p_ref", 3, "m"), ContextField("s", 1, "1", (lo,), (hi,)),
                ContextField("bias", 1, "1", (1.0,), (1.0,))]

    def anatomy(self, s: float) -> TriangleMesh:
        """The anatomy scaled by ``s`` about the entry point (cached)."""
        s = float(s)
        if not s > 0:
            raise ValueError(f"context: anatomy scale s must be positive, got {s}")
        if s not in self._scaled:
            if len(self._scaled) > 64:
                self._scaled.clear()
            self._scaled[s] = self.mesh if s == 1.0 else self.mesh.scaled(s)
        return self._scaled[s]

    def nominal_start(self) -> torch.Tensor:
        if self.start_point is None:
            self.start_point = tuple(self.choose_start().tolist())
        return torch.tensor(self.start_point, dtype=torch.float64)

    def sample_contexts(self, n, generator):
        lo, hi = self.scale_range
        u = torch.rand(n, 4, generator=generator, dtype=torch.float64)
        s = lo + (hi - lo) * u[:, 0]
        p0 = self.nominal_start()
        out = []
        for i in range(n):  # one surface projection per context (its own scaled mesh), near the scaled start
            off = (u[i, 1:] * 2 - 1) * self.start_noise
            seed = s[i] * p0
            out.append(self.anatomy(float(s[i])).project_near((seed + off)[None], seed[None],
                                                              1.25 * float(off.norm()) + 1e-3)[0][0])
        p = torch.stack(out)
        return torch.cat((p, s[:, None], torch.ones(n, 1, dtype=torch.float64)), -1)

    def environment(self, kappa):
        k = self.check_context(kappa)
        return self.anatomy(float(k[3]))

    def context_from_scan(self, points, start=None):
        """The anatomy's scale ``s`` about the entry point fitted to the scan
        (:func:`~.scan.fit_scale`), and ``p_ref``: ``start`` (or the scaled nominal start)
        projected onto the scaled anatomy."""
        from .scan import MAX_RESIDUAL_M, fit_scale

        s, res = fit_scale(self.mesh, points)
        if res > MAX_RESIDUAL_M:
            raise ValueError(f"--scan: the anatomy does not fit the scan (RMS residual {1e3 * res:.2f} mm at s = "
                             f"{s:.3f}, more than {1e3 * MAX_RESIDUAL_M:g} mm): check --scan-scale and --scan-transform")
        seed = (s * self.nominal_start()) if start is None else torch.as_tensor(start, dtype=torch.float64)
        p = self.anatomy(s).project(seed[None])[0]
        return torch.cat((p, torch.tensor([s, 1.0], dtype=torch.float64))), res

    def _frame(self, surf, p):
        q, n = surf.project_near(p[None], p[None], 2e-3)
        q, n = q[0], n[0]
        z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        e1 = z - (z @ n) * n
        if float(e1.norm()) < 1e-6:  # wall facing straight down/up: use x instead
            x = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
            e1 = x - (x @ n) * n
        e1 = e1 / e1.norm()
        return q, n, e1, torch.linalg.cross(n, e1)

    def workspace_center(self):
        return self.nominal_start()

    def tangent_frame(self, kappa):
        k = self.check_context(kappa)
        p, n, e1, e2 = self._frame(self.environment(k), k[:3])
        return p, e1, e2, n

    def _diamond(self, k):
        """Dense surface polyline of the diamond and its vertices' arc-length fractions (cached)."""
        key = tuple(k.tolist())
        if key in self._curves:
            return self._curves[key]
        surf = self.environment(k)
        p, n, e1, e2 = self._frame(surf, k[:3])
        a, b = (h * float(k[3]) for h in self.half_diagonals)
        legs = torch.stack((a * e1 + b * e2, a * e1 - b * e2, -a * e1 - b * e2, -a * e1 + b * e2))
        step = 2.5e-4 * float(k[3])
        # the diamond drawn on the surface like a pen: each edge marched from the previous point
        # along its tangent-plane direction (continuous whatever the anatomy's folds)
        lap, ends = surf.march(p, legs[:3], torch.linalg.vector_norm(legs[:3], dim=-1), step, goal=p)
        lap[0] = p
        s_lap = torch.cat((torch.zeros(1, dtype=torch.float64),
                           torch.cumsum(torch.linalg.vector_norm(lap[1:] - lap[:-1], dim=-1), 0)))
        at = (s_lap[ends[:3]] / s_lap[-1]).tolist()  # the vertices' fractions of one lap
        dense = torch.cat((lap, lap.flip(0)[1:]), 0)  # once round and back the same way
        fr = torch.tensor([x / 2 for x in at] + [0.5] + [1 - x / 2 for x in reversed(at)], dtype=torch.float64)
        out = (dense, fr)
        if len(self._curves) > 256:
            self._curves.clear()
        self._curves[key] = out
        return out

    def via_fractions(self, kappa):
        return self._diamond(self.check_context(kappa))[1]

    def ideal_curve(self, kappa, n_points=400):
        k = self.check_context(kappa)
        surf = self.environment(k)
        dense, _ = self._diamond(k)
        chord = resample_polyline(dense, n_points)  # chords of steps of 0.25 mm x s: back onto the surface
        curve = surf.project_near(chord, chord, 1e-3 * float(k[3]))[0]
        curve[0] = curve[-1] = dense[0]
        return curve

    def start_probes(self, p, e1, e2):
        """Where a nominal start ``p`` (with its tangent axes) must reach to be usable: the
        diamond's other corners (at s = 1). ``(P, 3)``."""
        a, b = self.half_diagonals
        return torch.stack((p + a * e1 + b * e2, p + 2 * a * e1, p + a * e1 - b * e2))

    def choose_start(self, n_candidates: int = 96, seed: int = 0, restarts: int = 6, shortlist: int = 8) -> torch.Tensor:
        """A nominal start on the (unscaled) mesh that the robot reaches with its body inside the
        cavity. IK from rest to a spread of surface points (``n_candidates`` face centroids); of
        those reached to 1e-4 m whose :meth:`start_probes` (the diamond's corners) are reached
        too, those whose start and corners the tip reaches at the ends of ``scale_range`` too (or
        that miss the fewest there) are kept; each start and its corners are solved again from ``restarts`` random configurations
        and scored by how many of them the robot misses and then by the body's largest depth in
        the tissue over the ones it reaches, each point's clearest solution
        (:func:`~tdcr_torch.tasks.clearance.clearest_start`); the ``shortlist`` best at ``s = 1``
        are scored at the ends of ``scale_range`` too, and the start with the fewest misses over
        the three scales and then the clearest worst depth is taken (the one nearest the reached
        points' centroid among equals). A person choosing where to work on a scan picks a site the instrument
        reaches without pushing its body through the wall."""
        from ..robot import TendonRobot
        from ..robot.ik import solve_ik
        from .clearance import ClearanceSettings, body_depths, clearest_start

        robot = TendonRobot(self.robot)
        m = self.mesh
        g = torch.Generator().manual_seed(seed)
        idx = torch.randperm(len(m.faces), generator=g)[:n_candidates]
        cand = m.triangles[idx].mean(1)
        print(f"[pleural] choosing a start among {len(cand)} surface points (reach, then the body's clearance) ...",
              file=sys.stderr)
        res = solve_ik(robot, cand, restarts=2, seed=seed)
        ok = res.error < 1e-4
        if not bool(ok.any()):
            raise ValueError(f"mesh: no reachable surface point found for robot {self.robot!r} on {m.name}; "
                             "give start_point in the task config or check mesh_scale/mesh_transform")
        pts, q_ok = cand[ok], res.q[ok]
        frames = [self._frame(m, p) for p in pts]
        corners = m.project(torch.stack([self.start_probes(p, e1, e2) for p, (_, _, e1, e2) in zip(pts, frames)])
                            .reshape(-1, 3)).reshape(len(pts), -1, 3)
        C, K = corners.shape[:2]
        r2 = solve_ik(robot, corners.reshape(-1, 3), q_ok.repeat_interleave(K, 0), restarts=1, seed=seed)
        good = (r2.error < 1e-4).reshape(C, K).all(1)
        if bool(good.any()):
            pts, corners, q_ok = pts[good], corners[good], q_ok[good]
        centre = pts.mean(0)
        probe = torch.cat((pts[:, None], corners), 1)  # (C, 1 + K, 3): the start and its corners
        settings = ClearanceSettings(barrier=0.0)

        def readings(rows: torch.Tensor, s: float) -> tuple[torch.Tensor, torch.Tensor]:
            """(R,) each: how many of each row's points the robot misses (1e-4 m) at scale s, and
            the largest, over the points it reaches, of the clearest body depth reaching them."""
            env = self.anatomy(s)
            x = (s * probe[rows]).reshape(-1, 3)
            r0 = solve_ik(robot, x, q_ok[rows].repeat_interleave(probe.shape[1], 0), restarts=0)
            q = clearest_start(robot, x, r0.q, r0.error, [env] * len(x), settings, 1e-5, restarts, seed)
            _, _, top = body_depths(robot, q, [env] * len(x), settings)
            miss = (torch.linalg.vector_norm(robot.fk(q).tip - x, dim=-1) >= 1e-4).reshape(len(rows), -1)
            top = torch.where(miss, torch.full_like(top.reshape(miss.shape), -torch.inf), top.reshape(miss.shape))
            return miss.sum(1), top.amax(1)

        def rank(misses: torch.Tensor, worst: torch.Tensor) -> torch.Tensor:  # fewest misses, then clearest
            return misses.to(worst) * 1e3 + worst.clamp(-1.0, 1.0)

        scales = sorted({float(v) for v in self.scale_range} - {1.0})
        missed = torch.zeros(len(pts), dtype=torch.long)  # first the tip alone: reached at the other scales?
        for s in scales:
            r = solve_ik(robot, (s * probe).reshape(-1, 3), q_ok.repeat_interleave(probe.shape[1], 0), restarts=restarts,
                         seed=seed)
            missed += (r.error >= 1e-4).reshape(len(pts), -1).sum(1)
        every = (missed == missed.min()).nonzero()[:, 0]
        pts, probe, q_ok = pts[every], probe[every], q_ok[every]
        every = torch.arange(len(pts))
        misses, worst = readings(every, 1.0)
        near_first = (pts - centre).norm(dim=-1).argsort(stable=True)  # ties go to the centroid's side
        order = near_first[rank(misses, worst)[near_first].argsort(stable=True)]
        short = order[:shortlist]
        misses, worst = misses[short], worst[short]
        for s in scales:
            m, w = readings(short, s)
            misses, worst = misses + m, torch.maximum(worst, w)
        return pts[short[rank(misses, worst).argsort(stable=True)[0]]]
