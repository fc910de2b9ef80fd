"""Environment surfaces with the queries the tasks need, batched in torch.

Every surface answers, for points ``p (..., 3)`` (m):

* :meth:`Surface.closest_point` -> the closest surface point ``(..., 3)`` and the unit surface
  normal there ``(..., 3)``, pointing to the side the robot works from (out of a sphere, into
  the cavity of an anatomy mesh, along the plane's normal);
* :meth:`Surface.distance` -> unsigned distance ``(...)``;
* :meth:`Surface.contains` -> ``(...)`` bool: inside the solid (sphere, behind the plane) or, for
  an anatomy mesh, inside the cavity;
* :meth:`Surface.signed_depth` -> ``(...)``: the clearance query, how deep points are in the
  *tissue* (m): positive behind the plane, inside a sphere, outside an anatomy's cavity;
  negative on the robot's side (minus the distance to the surface); differentiable in ``p``
  (the gradient is the unit normal into the tissue), and :meth:`Surface.penetration`
  ``= max(0, signed_depth + radius)`` for a tube of ``radius`` about the points.

Meshes use a brute-force point–triangle closest point (exact; a fused C kernel,
``csrc/closest_point.c``, built at first use by :mod:`tdcr_torch.utils.cbuild`, with the chunked
torch form as reference and fallback) and the generalized winding number for inside/outside, so
an open mesh (a segmented anatomy, open where the robot enters) works; no spatial-index
dependency is needed at these mesh sizes (≤ ~10^4 triangles).
"""

from __future__ import annotations

import ctypes
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..utils.threads import thread_count

__all__ = ["Surface", "Plane", "Sphere", "SphereUnion", "TriangleMesh", "parse_transform"]

_KW = dict(dtype=torch.float64)


def _t(x) -> Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


class Surface:
    """Interface: see the module docstring."""

    def closest_point(self, p: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def distance(self, p: Tensor) -> Tensor:
        return torch.linalg.vector_norm(self.closest_point(p)[0] - p, dim=-1)

    def contains(self, p: Tensor) -> Tensor:
        raise NotImplementedError

    def signed_depth(self, p: Tensor) -> Tensor:
        """Depth ``(...)`` (m) of points ``p (..., 3)`` in the tissue: the distance to the surface,
        positive on the tissue side, negative on the robot's side. Differentiable in ``p``."""
        raise NotImplementedError

    def penetration(self, p: Tensor, radius: float = 0.0) -> Tensor:
        """How far ``(...)`` (m) a ball of ``radius`` (m) about each point reaches into the tissue:
        ``max(0, signed_depth + radius)``; its gradient is the unit normal into the tissue where
        it is positive, zero elsewhere."""
        return (self.signed_depth(p) + radius).clamp_min(0.0)

    def project(self, p: Tensor) -> Tensor:
        """Closest surface points ``(..., 3)``."""
        return self.closest_point(p)[0]

    def placed(self, scale: float = 1.0, translation=(0.0, 0.0, 0.0), about=(0.0, 0.0, 0.0)) -> "Surface":
        """This surface scaled by ``scale`` about the point ``about`` and then moved by
        ``translation`` (m): ``x -> about + scale (x − about) + translation``."""
        raise NotImplementedError(f"{type(self).__name__} cannot be placed")

    def project_near(self, p: Tensor, seed: Tensor, radius) -> tuple[Tensor, Tensor]:
        """Closest points ``(..., 3)`` and unit normals ``(..., 3)`` among the surface within
        ``radius`` (m, scalar or ``(...)``) of ``seed (..., 3)``: the projection a continuous
        surface walk uses (the seed is the previous foot point), so a point cannot jump to a
        far part of the surface that happens to be about as close. Analytic surfaces (plane,
        spheres) have no such far parts: there it is :meth:`closest_point`."""
        return self.closest_point(p)

    def follow(self, p: Tensor, normals: bool = True) -> tuple[Tensor, Tensor | None]:
        """Foot points ``(P, 3)`` and normals ``(P, 3)`` of a dense polyline ``p (P, 3)`` near the
        surface, projected in order, each near the previous foot point (within twice its
        distance from it, which always holds the local closest point): a continuous path on
        the surface wherever the polyline stays closer to the local part of the surface than to
        any other. Analytic surfaces: :meth:`closest_point`. ``normals=False``: the normals may
        be left out (``None``; a mesh's cost as much as the walk)."""
        if type(self).project_near is Surface.project_near:
            return self.closest_point(p)
        q0, n0 = self.closest_point(p[:1])
        fast = getattr(self, "_follow_native", None)
        if fast is not None:
            out = fast(p, q0[0], normals)
            if out is not None:
                return out
        feet, nrms = [q0[0]], [n0[0]]
        for x in p[1:]:
            f = feet[-1]
            q, n = self.project_near(x[None], f[None], 2 * float((x - f).norm()) + 1e-4)
            feet.append(q[0])
            nrms.append(n[0])
        return torch.stack(feet), torch.stack(nrms)

    def march(self, start: Tensor, headings: Tensor, lengths, step: float = 2.5e-4,
              goal: Tensor | None = None) -> tuple[Tensor, list[int]]:
        """A path drawn on the surface like a pen: from ``start (3,)`` (on the surface), for
        each leg ``e`` a march of ``lengths[e]`` m in steps of at most ``step`` m along the
        fixed direction ``headings[e] (3,)`` projected into the local tangent plane, each step
        projected near the previous foot point. Where the heading is nearly along the normal
        (the surface turned by ~90°) the last heading is carried on. Returns the path ``(n, 3)``
        and the index in it where each leg ends. Every step is local, so the path is continuous
        (a hand could trace it) on any mesh, and unchanged by a rigid motion or a change of units
        of surface and arguments together.

        With ``goal (3,)``, a last leg marches towards it (the direction to the goal projected
        into the tangent plane) until within one step, for at most three times the straight
        distance, and ends exactly at it: a closed figure on a curved surface does not close by
        itself. A mesh bridges what such a march cannot reach by its shortest edge path."""
        x, nrm = self.project_near(start[None], start[None], 1e-6)
        x, nrm = x[0], nrm[0]
        pts, ends = [x], []
        d_prev = None
        for hd, ln in zip(headings, torch.as_tensor(lengths, dtype=torch.float64).reshape(-1).tolist()):
            n_steps = max(1, int(math.ceil(ln / step)))
            h = ln / n_steps
            hd = hd / hd.norm()
            for _ in range(n_steps):
                d = hd - (hd @ nrm) * nrm
                if float(d.norm()) < 0.2 and d_prev is not None:
                    d = d_prev - (d_prev @ nrm) * nrm
                d = d / d.norm().clamp_min(1e-300)
                y, n2 = self.project_near((x + h * d)[None], x[None], 2 * h)
                x, nrm, d_prev = y[0], n2[0], d
                pts.append(x)
            ends.append(len(pts) - 1)
        if goal is not None:
            h = step
            for _ in range(max(4, int(math.ceil(3 * float((goal - x).norm()) / h)))):
                g = goal - x
                if float(g.norm()) <= h:
                    break
                d = g - (g @ nrm) * nrm
                d = (d if float(d.norm()) > 1e-3 * float(g.norm()) else g) / d.norm().clamp_min(1e-300)
                y, n2 = self.project_near((x + h * d)[None], x[None], 2 * h)
                x, nrm = y[0], n2[0]
                pts.append(x)
            if float((goal - x).norm()) > 2 * h and hasattr(self, "edge_path"):  # stuck behind a fold
                pts.extend(self.edge_path(x, goal, h)[1:-1])
            pts.append(goal)
            ends.append(len(pts) - 1)
        return torch.stack(pts), ends


@dataclass
class Plane(Surface):
    """The plane through ``origin`` spanned by the unit ``width`` and ``height`` axes; its
    ``normal = width × height`` points to the robot's side."""

    origin: Tensor
    width: Tensor
    height: Tensor

    def __post_init__(self):
        self.origin, self.width, self.height = _t(self.origin), _t(self.width), _t(self.height)
        self.width = self.width / self.width.norm()
        self.height = self.height - (self.height @ self.width) * self.width
        self.height = self.height / self.height.norm()

    @property
    def normal(self) -> Tensor:
        return torch.linalg.cross(self.width, self.height)

    def placed(self, scale=1.0, translation=(0.0, 0.0, 0.0), about=(0.0, 0.0, 0.0)):
        a = _t(about)
        return Plane(a + scale * (self.origin - a) + _t(translation), self.width, self.height)

    def closest_point(self, p):
        n = self.normal.to(p)
        d = ((p - self.origin.to(p)) * n).sum(-1, keepdim=True)
        return p - d * n, n.expand_as(p)

    def contains(self, p):
        return ((p - self.origin.to(p)) * self.normal.to(p)).sum(-1) < 0

    def signed_depth(self, p):
        """Behind the plane (against its normal) is tissue."""
        return -((p - self.origin.to(p)) * self.normal.to(p)).sum(-1)

    def to_plane(self, p: Tensor) -> Tensor:
        """Coordinates ``(width, normal, height)`` of ``p`` relative to ``origin``. ``(..., 3)``."""
        d = p - self.origin.to(p)
        return torch.stack(((d * self.width.to(p)).sum(-1), (d * self.normal.to(p)).sum(-1),
                            (d * self.height.to(p)).sum(-1)), -1)

    def rectangle_points(self, ua: Tensor, ub: Tensor, size: tuple[float, float]) -> Tensor:
        """Points ``(n, 3)`` on the plane in the ``size = (width, height)`` rectangle centred on
        ``origin``, from unit samples ``ua, ub (n,)`` in ``[0, 1)``."""
        a = (ua - 0.5) * size[0]
        b = (ub - 0.5) * size[1]
        return self.from_plane(torch.stack((a, torch.zeros_like(a), b), -1))

    def from_plane(self, c: Tensor) -> Tensor:
        """Inverse of :meth:`to_plane`."""
        return (self.origin.to(c) + c[..., :1] * self.width.to(c) + c[..., 1:2] * self.normal.to(c)
                + c[..., 2:3] * self.height.to(c))


@dataclass
class Sphere(Surface):
    """Sphere of ``radius`` (m) about ``center``; normals point outwards."""

    center: Tensor
    radius: float

    def __post_init__(self):
        self.center = _t(self.center)

    def placed(self, scale=1.0, translation=(0.0, 0.0, 0.0), about=(0.0, 0.0, 0.0)):
        a = _t(about)
        return Sphere(a + scale * (self.center - a) + _t(translation), scale * self.radius)

    def closest_point(self, p):
        d = p - self.center.to(p)
        nd = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        n = torch.where(nd > 0, d / nd.clamp_min(1e-300), torch.tensor([0.0, 0.0, 1.0]).to(p))
        return self.center.to(p) + self.radius * n, n

    def distance(self, p):
        return (torch.linalg.vector_norm(p - self.center.to(p), dim=-1) - self.radius).abs()

    def contains(self, p):
        return torch.linalg.vector_norm(p - self.center.to(p), dim=-1) < self.radius

    def signed_depth(self, p):
        """The solid sphere is tissue: ``radius − |p − center|``."""
        return self.radius - torch.linalg.vector_norm(p - self.center.to(p), dim=-1)


@dataclass
class SphereUnion(Surface):
    """Boundary of a union of spheres (closest point over the members' visible parts)."""

    spheres: list

    def placed(self, scale=1.0, translation=(0.0, 0.0, 0.0), about=(0.0, 0.0, 0.0)):
        return SphereUnion([m.placed(scale, translation, about) for m in self.spheres])

    def closest_point(self, p):
        best_q, best_n, best_d = None, None, None
        for i, s in enumerate(self.spheres):
            q, n = s.closest_point(p)
            d = torch.linalg.vector_norm(q - p, dim=-1)
            # a point hidden inside another member is not on the union's boundary
            for j, o in enumerate(self.spheres):
                if j != i:
                    d = torch.where(torch.linalg.vector_norm(q - o.center.to(p), dim=-1) < o.radius * (1 - 1e-12),
                                    torch.full_like(d, math.inf), d)
            if best_d is None:
                best_q, best_n, best_d = q, n, d
            else:
                m = d < best_d
                best_q = torch.where(m[..., None], q, best_q)
                best_n = torch.where(m[..., None], n, best_n)
                best_d = torch.minimum(d, best_d)
        return best_q, best_n

    def contains(self, p):
        out = torch.zeros(p.shape[:-1], dtype=torch.bool, device=p.device)
        for s in self.spheres:
            out |= s.contains(p)
        return out

    def signed_depth(self, p):
        """The largest member depth: exact outside the union (minus the distance to it), and
        inside it the depth into the deepest member sphere (a lower bound of the distance to the
        union's boundary where two members overlap)."""
        return torch.stack([s.signed_depth(p) for s in self.spheres]).amax(0)


def parse_transform(spec) -> np.ndarray:
    """A rigid transform from a YAML/CLI value: ``None`` (identity), a 4x4 matrix (16 numbers,
    row-major, or nested), or ``[x, y, z, roll, pitch, yaw]`` (m, rad; R = Rz(yaw) Ry(pitch) Rx(roll)).
    Returns a ``(4, 4)`` float64 array; raises ``ValueError`` naming ``mesh_transform``."""
    if spec is None:
        return np.eye(4)
    if isinstance(spec, str):
        try:
            spec = [float(v) for v in spec.replace(",", " ").split()]
        except ValueError:
            raise ValueError(f"mesh_transform: expected numbers, got {spec!r}") from None
    a = np.asarray(spec, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError("mesh_transform: contains NaN or inf")
    if a.size == 6:
        x, y, z, r, pt, yw = a
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(pt), math.sin(pt), math.cos(yw), math.sin(yw)
        R = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                      [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                      [-sp, cp * sr, cp * cr]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [x, y, z]
        return T
    if a.size == 16:
        T = a.reshape(4, 4)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("mesh_transform: the 4x4 matrix is not a rigid transform")
        return T
    raise ValueError(f"mesh_transform: expected 6 numbers (x y z roll pitch yaw) or 16 (4x4), got {a.size}")


class TriangleMesh(Surface):
    """A triangle mesh, open or closed (``vertices (V, 3)`` m, ``faces (F, 3)`` int).

    ``inside`` is decided by the generalized winding number ``w(p)`` (Jacobson et al. 2013):
    ``|w| > 0.5``. That is robust for meshes with holes, such as a pleural cavity open where the
    robot enters. Normals are oriented into the enclosed region (the cavity) automatically.
    """

    def __init__(self, vertices, faces, name: str = "mesh", chunk: int = 400_000, _oriented: bool = False):
        V = _t(vertices)
        Fi = torch.as_tensor(np.asarray(faces, dtype=np.int64))
        if V.ndim != 2 or V.shape[1] != 3 or Fi.ndim != 2 or Fi.shape[1] != 3 or len(Fi) == 0:
            raise ValueError(f"{name}: expected vertices (V, 3) and faces (F, 3), got {tuple(V.shape)}, {tuple(Fi.shape)}")
        if int(Fi.min()) < 0 or int(Fi.max()) >= len(V):
            raise ValueError(f"{name}: face indices out of range")
        if not bool(torch.isfinite(V).all()):
            raise ValueError(f"{name}: vertices contain NaN or inf")
        self.name = name
        self.vertices, self.faces = V, Fi
        self._chunk = chunk
        self._tri()
        if _oriented:
            return
        # Orientation: the winding number is ~+1 inside an outward-wound surface and ~-1 inside an
        # inward-wound one; probing both sides of a face gives ~+1 or ~-1 in sum. Flip if < 0.
        sub = slice(None, None, max(1, len(self.faces) // 256))
        c, fn = self.triangles.mean(1)[sub], self._fn[sub]
        eps = 1e-3 * float(torch.sqrt(self._area2.mean()))
        side = self.winding_number(c - eps * fn) + self.winding_number(c + eps * fn)
        if float(side.mean()) < 0:
            self.faces = self.faces[:, [0, 2, 1]]
            self._tri()

    def _tri(self):
        self.triangles = self.vertices[self.faces]  # (F, 3, 3)
        self._corners_soa = [self.triangles[:, k].T.contiguous() for k in range(3)]  # a, b, c: (3, F)
        n = torch.linalg.cross(self.triangles[:, 1] - self.triangles[:, 0], self.triangles[:, 2] - self.triangles[:, 0])
        self._area2 = torch.linalg.vector_norm(n, dim=-1)
        self._fn = n / self._area2.clamp_min(1e-300)[:, None]  # outward for a positively wound mesh
        cen = self.triangles.mean(1)
        self._centers_soa = cen.T.contiguous()  # (3, F)
        self._radii = torch.linalg.vector_norm(self.triangles - cen[:, None], dim=-1).max(1).values.contiguous()
        vn = torch.zeros_like(self.vertices)
        for k in range(3):  # area-weighted (n is twice the area times the unit normal), into the cavity
            vn.index_add_(0, self.faces[:, k], -n)
        self._vertex_normals = vn / torch.linalg.vector_norm(vn, dim=-1, keepdim=True).clamp_min(1e-300)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_file(cls, path, scale: float = 1.0, transform=None) -> "TriangleMesh":
        """Load STL/OBJ/PLY (anything trimesh reads). ``scale`` multiplies the file's units into
        metres (3D Slicer exports millimetres: 0.001); ``transform`` (see :func:`parse_transform`)
        then maps the scaled mesh into the robot base frame."""
        import trimesh

        path = Path(path)
        if not path.exists():
            raise ValueError(f"mesh: file not found: {path}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"mesh_scale: must be a positive number, got {scale!r}")
        try:
            m = trimesh.load(str(path), force="mesh")
        except Exception as e:  # trimesh raises many types for unreadable files
            raise ValueError(f"mesh: cannot read {path}: {e}") from None
        if not hasattr(m, "faces") or len(m.faces) == 0:
            raise ValueError(f"mesh: {path} holds no triangles")
        T = parse_transform(transform)
        V = np.asarray(m.vertices, dtype=np.float64) * float(scale)
        V = V @ T[:3, :3].T + T[:3, 3]
        return cls(V, np.asarray(m.faces), name=str(path))

    def scaled(self, s: float, about=(0.0, 0.0, 0.0)) -> "TriangleMesh":
        """The mesh scaled by ``s`` about the point ``about`` (m)."""
        if not s > 0:
            raise ValueError(f"scale: must be positive, got {s}")
        a = _t(about)
        return TriangleMesh(a + s * (self.vertices - a), self.faces, name=self.name, _oriented=True)

    def placed(self, scale=1.0, translation=(0.0, 0.0, 0.0), about=(0.0, 0.0, 0.0)):
        if not scale > 0:
            raise ValueError(f"scale: must be positive, got {scale}")
        a = _t(about)
        return TriangleMesh(a + scale * (self.vertices - a) + _t(translation), self.faces, name=self.name,
                            _oriented=True)

    def save(self, path) -> None:
        """Write STL/OBJ/PLY via trimesh, atomically."""
        import os
        import tempfile

        import trimesh

        path = Path(path)
        m = trimesh.Trimesh(self.vertices.numpy(), self.faces.numpy(), process=False)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix)
        os.close(fd)
        try:
            m.export(tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    # ------------------------------------------------------------------ queries
    def closest_point(self, p, native: bool = True):
        """Closest mesh points and the face normals there (into the cavity). ``native=False``
        uses the chunked torch form (the reference) instead of the C kernel."""
        shape = p.shape[:-1]
        P = p.reshape(-1, 3).to(torch.float64)
        fn = _kernel("tdcr_closest_point") if native and P.device.type == "cpu" else None
        if fn is not None:
            P = P.contiguous()
            q = torch.empty_like(P)
            fi = torch.empty(len(P), dtype=torch.int64)
            a, b, c = self._corners_soa
            fn(len(P), len(self.faces), P.data_ptr(), a.data_ptr(), b.data_ptr(), c.data_ptr(), q.data_ptr(),
               fi.data_ptr(), torch.get_num_threads())
        else:
            step = max(1, self._chunk // len(self.faces))
            parts = [_closest_on_triangles(c, self.triangles) for c in P.split(step)]
            q, fi = torch.cat([x[0] for x in parts]), torch.cat([x[1] for x in parts])
        n = -self._fn[fi]  # into the cavity
        return q.reshape(*shape, 3).to(p), n.reshape(*shape, 3).to(p)

    def distance(self, p, native: bool = True):
        """Distances ``(...)`` (m) of points ``p (..., 3)`` to the mesh: exact, by the clustered C
        kernel where built (leaves that cannot hold a closer triangle are skipped), else by
        :meth:`closest_point`."""
        P = p.reshape(-1, 3).to(torch.float64).contiguous()
        fast = self._closest_clustered(P) if native and p.device.type == "cpu" else None
        if fast is None:
            return super().distance(p)
        return torch.linalg.vector_norm(fast[0] - P, dim=-1).reshape(p.shape[:-1]).to(p)

    def project_near(self, p, seed, radius, native: bool = True):
        """Closest points among the triangles whose bounding spheres come within ``radius`` of
        ``seed`` (falling back to all triangles where none does), with the *smooth* normal there
        (vertex normals interpolated barycentrically, into the cavity): continuous along a walk,
        unlike the per-face normal of :meth:`closest_point`. See :meth:`Surface.project_near`."""
        q, fi, shape = self._near(p, seed, radius, native)
        n = self.smooth_normal(q, fi)
        return q.reshape(*shape, 3).to(p), n.reshape(*shape, 3).to(p)

    def _near(self, p, seed, radius, native: bool = True):
        shape = p.shape[:-1]
        P = p.reshape(-1, 3).to(torch.float64).contiguous()
        S = torch.as_tensor(seed, dtype=torch.float64).expand(*shape, 3).reshape(-1, 3).contiguous()
        r = torch.as_tensor(radius, dtype=torch.float64).expand(shape).reshape(-1).contiguous()
        fn = _kernel("tdcr_closest_point_near") if native and P.device.type == "cpu" else None
        if fn is not None:
            q = torch.empty_like(P)
            fi = torch.empty(len(P), dtype=torch.int64)
            a, b, c = self._corners_soa
            fn(len(P), len(self.faces), P.data_ptr(), S.data_ptr(), r.data_ptr(), a.data_ptr(), b.data_ptr(),
               c.data_ptr(), self._centers_soa.data_ptr(), self._radii.data_ptr(), q.data_ptr(), fi.data_ptr(),
               torch.get_num_threads())
        else:
            step = max(1, self._chunk // len(self.faces))
            qs, fis = [], []
            for x, sd, rr in zip(P.split(step), S.split(step), r.split(step)):
                near = (torch.cdist(sd, self._centers_soa.T) - self._radii) <= rr[:, None]
                near = near | ~near.any(1, keepdim=True)  # none near: all triangles
                q1, f1 = _closest_on_triangles(x, self.triangles, near)
                qs.append(q1)
                fis.append(f1)
            q, fi = torch.cat(qs), torch.cat(fis)
        return q, fi, shape

    def edge_path(self, a: Tensor, b: Tensor, step: float) -> Tensor:
        """A path on the mesh from ``a (3,)`` to ``b (3,)`` (both on it): the shortest path
        along the mesh's edges (Dijkstra) between the corners of their triangles, sampled every
        ``step`` m or less. ``(n, 3)``, every point on the surface. The bridge of last resort for
        a march that cannot reach its goal across a fold."""
        import heapq

        if getattr(self, "_adj", None) is None:
            F = self.faces.tolist()
            V = self.vertices
            adj: dict[int, dict[int, float]] = {}
            for f in F:
                for i, j in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
                    w = float((V[i] - V[j]).norm())
                    adj.setdefault(i, {})[j] = w
                    adj.setdefault(j, {})[i] = w
            self._adj = adj
        (qa, qb), fis, _ = self._near(torch.stack((a, b)), torch.stack((a, b)), 1e-9)
        src = {int(v): float((self.vertices[v] - a).norm()) for v in self.faces[fis[0]]}
        dst = {int(v): float((self.vertices[v] - b).norm()) for v in self.faces[fis[1]]}
        dist, prev = dict(src), {}
        heap = [(d, v) for v, d in src.items()]
        heapq.heapify(heap)
        best, end = math.inf, None
        while heap:
            d, v = heapq.heappop(heap)
            if d > dist.get(v, math.inf) or d >= best:
                continue
            if v in dst and d + dst[v] < best:
                best, end = d + dst[v], v
            for u, w in self._adj.get(v, {}).items():
                if d + w < dist.get(u, math.inf):
                    dist[u], prev[u] = d + w, v
                    heapq.heappush(heap, (d + w, u))
        chain = [end]
        while chain[-1] in prev:
            chain.append(prev[chain[-1]])
        knots = torch.cat((a[None], self.vertices[chain[::-1]], b[None]))
        out = [a[None]]
        for x, y in zip(knots[:-1], knots[1:]):
            n = max(1, int(math.ceil(float((y - x).norm()) / step)))
            out.append(x + torch.linspace(0, 1, n + 1, dtype=x.dtype)[1:, None] * (y - x))
        return torch.cat(out)

    def _follow_native(self, p: Tensor, seed0: Tensor, normals: bool = True):
        """:meth:`Surface.follow` in C (``None`` where the kernels are unavailable), by the leaves
        of :attr:`_follow_clusters`: the foot points and triangles of the walk over every
        triangle (``tdcr_follow``, the kernels' reference), visiting only the leaves near each seed."""
        fn = _kernel("tdcr_follow_clustered")
        if fn is None or p.device.type != "cpu":
            return None
        P = p.reshape(-1, 3).to(torch.float64).contiguous()
        s0 = seed0.to(torch.float64).contiguous()
        q = torch.empty_like(P)
        fi = torch.empty(len(P), dtype=torch.int64)
        order, start, a, b, c, lc, lr, cen, rad = self._follow_clusters
        fn(P.shape[0], self.faces.shape[0], P.data_ptr(), s0.data_ptr(), ctypes.c_double(1e-4), a.data_ptr(),
           b.data_ptr(), c.data_ptr(), lr.shape[0], start.data_ptr(), lc.data_ptr(), lr.data_ptr(), cen.data_ptr(),
           rad.data_ptr(), order.data_ptr(), q.data_ptr(), fi.data_ptr())
        return q.to(p), (self.smooth_normal(q, fi).to(p) if normals else None)

    @property
    def _follow_clusters(self):
        """:attr:`_clusters` for the surface walk (built once): ``(order, start, a, b, c, leaf
        centre (3, L), leaf radius (L,), triangle centre (3, F), triangle radius (F,))`` in the
        clustered order, each leaf's radius grown to hold its triangles' bounding spheres (and a
        relative 1e-9 more: a leaf the walk skips holds no triangle its sphere test would keep)."""
        fcl = getattr(self, "_follow_cache", None)
        if fcl is not None:
            return fcl
        order, start, a, b, c, lc, _, _ = self._clusters
        cen = self._centers_soa[:, order].contiguous()
        rad = self._radii[order].contiguous()
        seg = torch.repeat_interleave(torch.arange(start.numel() - 1), start.diff())
        reach = torch.linalg.vector_norm(cen.T - lc.T[seg], dim=-1) + rad
        lr = torch.zeros(start.numel() - 1, dtype=torch.float64).scatter_reduce_(0, seg, reach, "amax")
        lr = (lr * (1 + 1e-9) + 1e-12).contiguous()
        fcl = (order.contiguous(), start.contiguous(), a, b, c, lc, lr, cen, rad)
        self._follow_cache = fcl
        return fcl

    def smooth_normal(self, q: Tensor, fi: Tensor) -> Tensor:
        """Unit normals ``(P, 3)`` into the cavity at points ``q (P, 3)`` on triangles ``fi (P,)``:
        area-weighted vertex normals interpolated with the barycentric coordinates."""
        tri = self.triangles[fi]
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        v0, v1, v2 = b - a, c - a, q - a
        d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
        d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
        den = (d00 * d11 - d01 * d01).clamp_min(1e-300)
        wb = (d11 * d20 - d01 * d21) / den
        wc = (d00 * d21 - d01 * d20) / den
        wa = 1 - wb - wc
        vn = self._vertex_normals[self.faces[fi]]  # (P, 3, 3)
        n = wa[:, None] * vn[:, 0] + wb[:, None] * vn[:, 1] + wc[:, None] * vn[:, 2]
        return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-300)

    def winding_number(self, p: Tensor, native: bool = True) -> Tensor:
        """Generalized winding number ``(...)`` (1 inside a closed positively-wound mesh, 0 outside).
        ``native=False`` uses the chunked torch form (the reference) instead of the C kernel."""
        shape = p.shape[:-1]
        P = p.reshape(-1, 3).to(torch.float64)
        fn = _kernel("tdcr_winding_number") if native and P.device.type == "cpu" else None
        if fn is not None:
            P = P.contiguous()
            w = torch.empty(len(P), dtype=torch.float64)
            a, b, c = self._corners_soa
            fn(len(P), len(self.faces), P.data_ptr(), a.data_ptr(), b.data_ptr(), c.data_ptr(), w.data_ptr(),
               torch.get_num_threads())
            return w.reshape(shape).to(p)
        step = max(1, self._chunk // len(self.faces))
        out = []
        for c in P.split(step):
            a = self.triangles[None, :, 0] - c[:, None]
            b = self.triangles[None, :, 1] - c[:, None]
            d = self.triangles[None, :, 2] - c[:, None]
            la, lb, ld = (torch.linalg.vector_norm(x, dim=-1) for x in (a, b, d))
            num = (a * torch.linalg.cross(b, d)).sum(-1)
            den = la * lb * ld + (a * b).sum(-1) * ld + (a * d).sum(-1) * lb + (b * d).sum(-1) * la
            out.append(torch.atan2(num, den).sum(-1) / (2 * math.pi))
        return torch.cat(out).reshape(shape).to(p)

    def contains(self, p):
        return self.winding_number(p).abs() > 0.5

    #: triangles per leaf of :attr:`_clusters`, and the distance (in leaf radii) beyond which a
    #: leaf enters the clustered winding number by its dipole term
    LEAF_SIZE = 16
    FAR_FIELD = 3.0

    @property
    def _clusters(self):
        """The triangles grouped into spatial leaves by a median split along the longest axis
        (built once): ``(order (F,), start (L + 1,), a, b, c (3, F) in that order, centre (3, L),
        radius (L,), vector area (3, L))``; each leaf's sphere holds its corners, its centre is
        its area-weighted centroid."""
        cl = getattr(self, "_cluster_cache", None)
        if cl is not None:
            return cl
        cen = self.triangles.mean(1).numpy()
        leaves: list[np.ndarray] = []
        stack = [np.arange(len(cen))]
        while stack:
            idx = stack.pop()
            if len(idx) <= self.LEAF_SIZE:
                leaves.append(idx)
                continue
            pts = cen[idx]
            ax = int(np.argmax(pts.max(0) - pts.min(0)))
            o = idx[np.argsort(pts[:, ax], kind="stable")]
            stack += [o[len(o) // 2:], o[: len(o) // 2]]
        order = torch.as_tensor(np.concatenate(leaves))
        start = torch.as_tensor(np.cumsum([0] + [len(x) for x in leaves]), dtype=torch.int64)
        tri = self.triangles[order]  # (F, 3, 3)
        va = 0.5 * torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
        area = torch.linalg.vector_norm(va, dim=-1)
        L = len(leaves)
        seg = torch.repeat_interleave(torch.arange(L), start.diff())
        A = torch.zeros(L, 3, dtype=torch.float64).index_add_(0, seg, va)
        w = torch.zeros(L, dtype=torch.float64).index_add_(0, seg, area)
        c = torch.zeros(L, 3, dtype=torch.float64).index_add_(0, seg, area[:, None] * tri.mean(1))
        plain = torch.zeros(L, 3, dtype=torch.float64).index_add_(0, seg, tri.mean(1)) / start.diff()[:, None]
        c = torch.where(w[:, None] > 0, c / w.clamp_min(1e-300)[:, None], plain)
        r = torch.zeros(L, dtype=torch.float64).scatter_reduce_(
            0, seg, torch.linalg.vector_norm(tri - c[seg][:, None], dim=-1).amax(-1), "amax")
        cl = (order, start, *[tri[:, k].T.contiguous() for k in range(3)], c.T.contiguous(), r.contiguous(),
              A.T.contiguous())
        self._cluster_cache = cl
        return cl

    def _clustered(self, p: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """Closest points ``(P, 3)``, their triangles ``(P,)`` (original indices) and the
        winding numbers ``(P,)`` of points ``p (P, 3)`` (float64, CPU) by the clustered C
        kernels, or ``None`` where they are not built."""
        fw = _kernel("tdcr_winding_number_clustered")
        P = p.contiguous()
        closest = self._closest_clustered(P) if fw is not None else None
        if closest is None:
            return None
        q, fi = closest
        order, start, a, b, c, lc, lr, lA = self._clusters
        n, L = P.shape[0], lr.shape[0]
        w = torch.empty(n, dtype=torch.float64)
        fw(n, self.faces.shape[0], P.data_ptr(), a.data_ptr(), b.data_ptr(), c.data_ptr(), L, start.data_ptr(),
           lc.data_ptr(), lr.data_ptr(), lA.data_ptr(), float(self.FAR_FIELD), w.data_ptr(), thread_count(n * L))
        return q, order[fi], w

    def _closest_clustered(self, P: Tensor) -> tuple[Tensor, Tensor] | None:
        """Closest points ``(P, 3)`` and their triangles in cluster order ``(P,)`` of contiguous
        float64 CPU points ``P (P, 3)`` by the clustered C kernel (exact), or ``None`` where it is
        not built."""
        fq = _kernel("tdcr_closest_point_clustered")
        if fq is None:
            return None
        order, start, a, b, c, lc, lr, _ = self._clusters
        n, L = P.shape[0], lr.shape[0]
        q = torch.empty_like(P)
        fi = torch.empty(n, dtype=torch.int64)
        fq(n, self.faces.shape[0], P.data_ptr(), a.data_ptr(), b.data_ptr(), c.data_ptr(), L, start.data_ptr(),
           lc.data_ptr(), lr.data_ptr(), q.data_ptr(), fi.data_ptr(), thread_count(n * L))
        return q, fi

    def signed_depth(self, p, native: bool = True):
        """Outside the cavity is tissue: the distance to the closest mesh point, positive where
        the winding number is at most 1/2 (robust on an open or imperfect mesh), negative inside.
        Gradient: the unit vector from the closest point, into the tissue (an autograd function).
        The C path clusters the triangles (:attr:`_clusters`): the closest point exactly (leaves
        that cannot hold a closer triangle skipped), the winding number with leaves farther than
        :attr:`FAR_FIELD` radii by their dipole term (Barill et al. 2018), which decides the side
        as the exact sum does except on the surface itself (``tests/test_clearance.py``);
        ``native=False``: the torch reference for both queries (exact). The clustered kernels run
        on :func:`~tdcr_torch.utils.threads.thread_count` threads for points × leaves of work
        (every point visits every leaf's sphere): a tracking IK's few points on one."""
        if torch.is_grad_enabled() and p.requires_grad:
            return _MeshDepth.apply(p, self, native)
        return _mesh_depth(p, self, native, False)[0]

    @property
    def bounds(self) -> Tensor:
        """``(2, 3)``: min and max corner (m)."""
        return torch.stack((self.vertices.min(0).values, self.vertices.max(0).values))


def _mesh_depth(p: Tensor, mesh: "TriangleMesh", native: bool, direction: bool) -> tuple[Tensor, Tensor | None]:
    """Signed depth ``(...)`` of points ``p (..., 3)`` in the tissue of ``mesh`` and, with
    ``direction``, its gradient ``(..., 3)``: the unit vector from the closest point, into the
    tissue (else ``None``)."""
    with torch.no_grad():
        P = p.reshape(-1, 3).to(torch.float64)
        fast = mesh._clustered(P) if native and P.device.type == "cpu" else None
        if fast is not None:
            q, _, w = fast
            q, inside = q.reshape(p.shape).to(p), (w.abs() > 0.5).reshape(p.shape[:-1])
        else:
            q, _ = mesh.closest_point(p, native=native)
            inside = mesh.winding_number(p, native=native).abs() > 0.5
        e = p - q
        d = torch.linalg.vector_norm(e, dim=-1)
        depth = torch.where(inside, -d, d)
        if not direction:
            return depth, None
        sign = torch.where(inside, -torch.ones_like(d), torch.ones_like(d))
        return depth, sign[..., None] * e / d.clamp_min(1e-300)[..., None]


class _MeshDepth(torch.autograd.Function):
    """Signed depth of points in a mesh's tissue, with the closest-point direction as gradient."""

    @staticmethod
    def forward(ctx, p, mesh, native):
        depth, direction = _mesh_depth(p, mesh, native, True)
        ctx.save_for_backward(direction)
        return depth

    @staticmethod
    def backward(ctx, g):
        (direction,) = ctx.saved_tensors
        return g[..., None] * direction, None, None


_P, _I64, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
_KERNELS = {  # C kernels of csrc/closest_point.c: argument types
    "tdcr_closest_point": [_I64, _I64, _P, _P, _P, _P, _P, _P, ctypes.c_int],
    "tdcr_closest_point_near": [_I64, _I64, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, ctypes.c_int],
    "tdcr_follow": [_I64, _I64, _P, _P, _D, _P, _P, _P, _P, _P, _P, _P],
    "tdcr_follow_clustered": [_I64, _I64, _P, _P, _D, _P, _P, _P, _I64, _P, _P, _P, _P, _P, _P, _P, _P],
    "tdcr_winding_number": [_I64, _I64, _P, _P, _P, _P, _P, ctypes.c_int],
    "tdcr_closest_point_clustered": [_I64, _I64, _P, _P, _P, _P, _I64, _P, _P, _P, _P, _P, ctypes.c_int],
    "tdcr_winding_number_clustered": [_I64, _I64, _P, _P, _P, _P, _I64, _P, _P, _P, _P, _D, _P, ctypes.c_int],
}


@functools.lru_cache(maxsize=None)
def _kernel(name: str):
    """A kernel of ``csrc/closest_point.c`` (``_KERNELS``), or ``None`` (torch is used; the
    closest-point kernel warns once). Resolved once per process (a query of a few points costs
    less than the lookup)."""
    from ..utils import cbuild

    return cbuild.function(Path(__file__).with_name("csrc") / "closest_point.c", name, tuple(_KERNELS[name]),
                           "closest-point" if name == "tdcr_closest_point" else None)


def _closest_on_triangles(p: Tensor, tri: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Closest point over all triangles (Ericson, *Real-Time Collision Detection* 5.1.5).

    ``p (P, 3)``, ``tri (F, 3, 3)`` -> closest point ``(P, 3)`` and the triangle index ``(P,)``.
    ``mask (P, F)`` bool, if given, restricts each point to its ``True`` triangles.
    """
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    x = p[:, None]
    ab, ac, ax = b - a, c - a, x - a
    d1, d2 = (ab * ax).sum(-1), (ac * ax).sum(-1)
    bx = x - b
    d3, d4 = (ab * bx).sum(-1), (ac * bx).sum(-1)
    cx = x - c
    d5, d6 = (ab * cx).sum(-1), (ac * cx).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = 1e-300
    # interior (barycentric) solution, then overwrite by the edge/vertex regions
    den = (va + vb + vc)
    den = torch.where(den.abs() < eps, torch.full_like(den, eps), den)
    v = vb / den
    w = vc / den
    q = a + ab * v[..., None] + ac * w[..., None]

    def put(mask, val):
        nonlocal q
        q = torch.where(mask[..., None], val, q)

    # edge BC
    e = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = (d4 - d3) / ((d4 - d3) + (d5 - d6)).clamp_min(eps)
    put(e, b + (c - b) * t[..., None])
    # edge AC
    e = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / (d2 - d6).clamp_min(eps)
    put(e, a + ac * t[..., None])
    # edge AB
    e = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / (d1 - d3).clamp_min(eps)
    put(e, a + ab * t[..., None])
    # vertices
    put((d6 >= 0) & (d5 <= d6), c.expand_as(q))
    put((d3 >= 0) & (d4 <= d3), b.expand_as(q))
    put((d1 <= 0) & (d2 <= 0), a.expand_as(q))
    dist = torch.linalg.vector_norm(q - x, dim=-1)
    if mask is not None:
        dist = torch.where(mask, dist, torch.full_like(dist, math.inf))
    i = dist.argmin(1)
    return q[torch.arange(len(p)), i], i
