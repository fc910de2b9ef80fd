"""The context read from a scan (issue 23): a task's template environment registered to scanned
points, giving the environment part of κ.

* :func:`read_scan`: points ``(N, 3)`` (m, robot base frame) from a mesh (STL/OBJ/PLY: its
  vertices) or a point cloud (XYZ text: three numbers per line), in the file's units
  (``scale``) and frame (``transform``, as :func:`~.geometry.parse_transform`).
* :func:`fit_scale`: the uniform scale ``s`` about a point that brings a template mesh onto the
  points (the pleural task's anatomy scale): a bounded 1-D minimisation of the trimmed mean
  squared point-to-surface distance, coarse grid on ``log s`` then golden-section. The scan is
  in the robot frame, where the task's context has this one degree of freedom; a general
  similarity (rotation, translation and scale) would have seven.
* :func:`fit_stacked_spheres`: two touching spheres, the second on top of the first along an
  axis (the double sphere): points split along the axis, an algebraic sphere fit per part, then
  Gauss–Newton on the centre of sphere 1 and both radii with the touching constraint, over the
  points nearer each sphere.

Each returns its RMS residual (m); the tasks
(:meth:`~tdcr_torch.tasks.base.Task.context_from_scan`) turn the fit into κ and refuse a poor one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .geometry import TriangleMesh, parse_transform

__all__ = ["read_scan", "fit_scale", "fit_stacked_spheres", "simulated_scan", "MAX_RESIDUAL_M"]

#: a fit whose RMS residual exceeds this (m) is refused (a scan with 0.5 mm noise fits to ~0.5 mm)
MAX_RESIDUAL_M = 2e-3
_TRIM = 0.9  # the share of points (the nearest) a fit scores: robust to stray points


def read_scan(path, scale: float = 1.0, transform=None, max_points: int = 20000) -> Tensor:
    """Scanned points ``(N, 3)`` (m, robot frame; at most ``max_points``, an even subsample).
    One-line ``ValueError`` naming ``--scan`` for a missing, unreadable or empty file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--scan: file not found: {path}")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"--scan-scale: must be a positive number, got {scale!r}")
    if path.suffix.lower() in (".xyz", ".txt", ".csv"):
        try:
            P = np.loadtxt(path, delimiter="," if path.suffix.lower() == ".csv" else None, ndmin=2)
        except ValueError as e:
            raise ValueError(f"--scan: cannot read {path}: {str(e).splitlines()[0]}") from None
        if P.shape[1] < 3:
            raise ValueError(f"--scan: {path}: expected three numbers per line, got {P.shape[1]}")
        P = P[:, :3]
    else:
        import trimesh

        try:
            m = trimesh.load(str(path))
        except Exception as e:  # noqa: BLE001 - trimesh raises many types for unreadable files
            raise ValueError(f"--scan: cannot read {path}: {e}") from None
        P = np.asarray(getattr(m, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(P) < 10 or not np.all(np.isfinite(P)):
        raise ValueError(f"--scan: {path}: expected at least 10 finite points, got {len(P)}")
    if len(P) > max_points:
        P = P[np.linspace(0, len(P) - 1, max_points).astype(np.int64)]
    try:
        T = parse_transform(transform)
    except ValueError as e:  # named for the mesh option it also parses
        raise ValueError(f"--scan-transform: {str(e).split(': ', 1)[-1]}") from None
    P = (P * float(scale)) @ T[:3, :3].T + T[:3, 3]
    return torch.as_tensor(P, dtype=torch.float64)


def _trimmed_rms(d: Tensor) -> float:
    d = d.sort().values[: max(1, int(_TRIM * len(d)))]
    return float(d.pow(2).mean().sqrt())


def fit_scale(template: TriangleMesh, points: Tensor, about=(0.0, 0.0, 0.0),
              bounds: tuple[float, float] = (0.25, 4.0)) -> tuple[float, float]:
    """The scale ``s`` (in ``bounds``) about ``about`` of ``template`` that best fits ``points
    (N, 3)``, and the fit's RMS residual (m, over the nearest 90 % of the points). The distance
    of ``x`` to the scaled mesh is ``s`` times that of ``about + (x − about)/s`` to the template,
    so one template serves every trial."""
    a = torch.as_tensor(about, dtype=torch.float64)
    X = points - a

    def cost(log_s: float) -> float:
        s = math.exp(log_s)
        return _trimmed_rms(s * template.distance(a + X / s))

    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    grid = np.linspace(lo, hi, 41)
    vals = [cost(g) for g in grid]
    i = int(np.argmin(vals))
    a_, b_ = grid[max(0, i - 1)], grid[min(len(grid) - 1, i + 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b_ - g * (b_ - a_), a_ + g * (b_ - a_)
    fc, fd = cost(c), cost(d)
    for _ in range(40):  # golden section to 1e-6 in log s
        if fc < fd:
            b_, d, fd = d, c, fc
            c = b_ - g * (b_ - a_)
            fc = cost(c)
        else:
            a_, c, fc = c, d, fd
            d = a_ + g * (b_ - a_)
            fd = cost(d)
        if b_ - a_ < 1e-6:
            break
    ls = 0.5 * (a_ + b_)
    return math.exp(ls), cost(ls)


def _algebraic_sphere(P: Tensor) -> tuple[Tensor, float]:
    """Least-squares sphere through points ``(n, 3)``: ``|x|² = 2 c·x + (r² − |c|²)``."""
    A = torch.cat((2 * P, torch.ones(len(P), 1, dtype=P.dtype)), 1)
    b = (P * P).sum(1)
    sol = torch.linalg.lstsq(A, b[:, None]).solution[:, 0]
    c = sol[:3]
    return c, float(torch.sqrt((sol[3] + c @ c).clamp_min(1e-12)))


def fit_stacked_spheres(points: Tensor, axis: Tensor, iterations: int = 30) -> tuple[Tensor, float, float, float]:
    """Two touching spheres fitted to ``points (N, 3)``, sphere 2 on top of sphere 1 along the
    unit ``axis (3,)``: ``c2 = c1 + (r1 + r2) axis``. Returns ``(c1 (3,), r1, r2, residual_m)``
    (RMS over the nearest 90 % of the points)."""
    h = axis / axis.norm()
    t = points @ h
    # split where the two parts' algebraic spheres fit best (the contact lies between them)
    best = None
    for q in np.linspace(0.2, 0.8, 13):
        cut = float(torch.quantile(t, float(q)))
        lo, hi = points[t <= cut], points[t > cut]
        if len(lo) < 4 or len(hi) < 4:
            continue
        c1, r1 = _algebraic_sphere(lo)
        c2, r2 = _algebraic_sphere(hi)
        res = float(((lo - c1).norm(dim=-1) - r1).pow(2).sum() + ((hi - c2).norm(dim=-1) - r2).pow(2).sum())
        if best is None or res < best[0]:
            best = (res, c1, r1, c2, r2)
    if best is None:
        raise ValueError("--scan: too few points to fit two spheres")
    _, c1, r1, c2, r2 = best
    # the touching constraint: start from the midpoint of the two estimates of sphere 1's centre
    c1 = 0.5 * (c1 + (c2 - (r1 + r2) * h))
    x = torch.cat((c1, torch.tensor([r1, r2], dtype=torch.float64)))

    def residuals(x, jacobian: bool = False):
        """Each point's signed distance to the nearer sphere ``(N,)`` and its Jacobian ``(N, 5)``
        in ``(c1, r1, r2)`` (``c2 = c1 + (r1 + r2) h``)."""
        c1, r1, r2 = x[:3], x[3], x[4]
        v1, v2 = points - c1, points - (c1 + (r1 + r2) * h)
        n1, n2 = v1.norm(dim=-1), v2.norm(dim=-1)
        d1, d2 = n1 - r1, n2 - r2
        first = d1.abs() <= d2.abs()
        r = torch.where(first, d1, d2)
        if not jacobian:
            return r
        u1, u2 = v1 / n1.clamp_min(1e-12)[:, None], v2 / n2.clamp_min(1e-12)[:, None]
        uh = u2 @ h
        J1 = torch.cat((-u1, -torch.ones_like(d1)[:, None], torch.zeros_like(d1)[:, None]), 1)
        J2 = torch.cat((-u2, -uh[:, None], (-uh - 1)[:, None]), 1)
        return r, torch.where(first[:, None], J1, J2)

    lam = 1e-3
    for _ in range(iterations):  # Levenberg–Marquardt on the 5 parameters, over the nearest 90 %
        r, J = residuals(x, jacobian=True)
        keep = r.abs() <= r.abs().quantile(_TRIM)
        r, J = r[keep], J[keep]
        H = J.T @ J
        step = torch.linalg.solve(H + lam * torch.diag(H.diagonal().clamp_min(1e-12)), -(J.T @ r))
        x_new = x + step
        if float(residuals(x_new)[keep].pow(2).sum()) < float(r.pow(2).sum()):
            x, lam = x_new, lam / 3
        else:
            lam *= 4
        if float(step.norm()) < 1e-10:
            break
    res = _trimmed_rms(residuals(x).abs())
    return x[:3].clone(), float(x[3]), float(x[4]), res


def simulated_scan(surfaces, n: int, coverage: float, noise_m: float, generator: torch.Generator,
                   toward: Tensor | None = None) -> Tensor:
    """A partial, noisy scan ``(≈ coverage n, 3)`` of ``surfaces`` (a :class:`TriangleMesh`, or
    :class:`~.geometry.Sphere` s): ``n`` points uniform by area on each, of which the
    ``coverage`` share facing ``toward`` (a unit direction; default random) from each surface's
    centroid is kept, plus Gaussian noise of ``noise_m`` (m) per axis. For testing a
    registration as issue 23 states it (30 % of the surface, 0.5 mm)."""
    from .geometry import Sphere

    if not isinstance(surfaces, (list, tuple)):
        surfaces = [surfaces]
    if toward is None:
        toward = torch.randn(3, generator=generator, dtype=torch.float64)
    toward = toward / toward.norm()
    area = [4 * math.pi * s.radius ** 2 if isinstance(s, Sphere) else float(s._area2.sum()) / 2 for s in surfaces]
    out = []
    for s, a in zip(surfaces, area):
        m = max(10, int(round(n * a / sum(area))))
        if isinstance(s, Sphere):
            d = torch.randn(m, 3, generator=generator, dtype=torch.float64)
            P = s.center + s.radius * d / d.norm(dim=-1, keepdim=True)
        else:
            f = torch.multinomial(s._area2, m, replacement=True, generator=generator)
            u = torch.rand(m, 2, generator=generator, dtype=torch.float64)
            flip = u.sum(1) > 1
            u[flip] = 1 - u[flip]
            t = s.triangles[f]
            P = t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])
        c = P.mean(0)
        cos = ((P - c) / (P - c).norm(dim=-1, keepdim=True).clamp_min(1e-12)) @ toward
        out.append(P[cos >= cos.quantile(1 - coverage)])
    P = torch.cat(out)
    return P + noise_m * torch.randn(P.shape, generator=generator, dtype=torch.float64)
