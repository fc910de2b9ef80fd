"""The project's default pleural anatomy: a deterministic stand-in, **not** patient data.

A pleura-like curved shell around the pleural robot's reachable space: a closed, smoothly lumpy
ellipsoidal cavity (semi-axes 0.075 × 0.05 × 0.10 m about ``(0, 0, 0.09)``) whose wall bulges
gently like a pleural space around a lung, with a circular entry opening of radius
``0.015 m`` where the robot enters at its base (the origin, pointing along +z). It is open, like a
segmented mesh, and generated from a UV grid (no randomness), so every run gets the same mesh.

For real anatomy, segment the pleural space (e.g. in 3D Slicer), export STL/OBJ/PLY and load it
with :meth:`tdcr_torch.tasks.geometry.TriangleMesh.from_file` (``mesh``, ``mesh_scale``,
``mesh_transform`` in the task YAML or on the command line).
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import TriangleMesh

__all__ = ["default_pleural_mesh"]


def default_pleural_mesh(n_lat: int = 36, n_lon: int = 72, opening_radius: float = 0.015) -> TriangleMesh:
    """The stand-in anatomy mesh (m, robot base frame)."""
    center = np.array([0.0, 0.0, 0.09])
    axes = np.array([0.075, 0.05, 0.10])
    lat = np.linspace(0, math.pi, n_lat + 1)  # 0 = top (+z), pi = bottom (towards the base)
    lon = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    Th, Ph = np.meshgrid(lat, lon, indexing="ij")
    # smooth lumps: a rib-like ripple around the side and a lung-shaped indentation on +x
    bump = 1.0 + 0.05 * np.sin(3 * Ph) * np.sin(Th) ** 2 - 0.08 * np.exp(-((Th - 1.3) ** 2 + (Ph - 0.0) ** 2) / 0.3)
    d = np.stack((np.sin(Th) * np.cos(Ph), np.sin(Th) * np.sin(Ph), np.cos(Th)), -1)
    P = center + d * axes * bump[..., None]
    verts = [P[0, 0]]  # north pole
    idx = {}
    for i in range(1, n_lat):
        for j in range(n_lon):
            idx[i, j] = len(verts)
            verts.append(P[i, j])
    verts.append(P[n_lat, 0])  # south pole (removed with the opening below)
    south = len(verts) - 1
    faces = []
    for j in range(n_lon):
        j2 = (j + 1) % n_lon
        faces.append((0, idx[1, j2], idx[1, j]))
        for i in range(1, n_lat - 1):
            a, b, c, e = idx[i, j], idx[i, j2], idx[i + 1, j], idx[i + 1, j2]
            faces += [(a, b, e), (a, e, c)]
        faces.append((idx[n_lat - 1, j], idx[n_lat - 1, j2], south))
    V = np.asarray(verts)
    F = np.asarray(faces)
    # entry opening: drop faces near the base on the bottom of the shell
    cen = V[F].mean(1)
    keep = ~((np.hypot(cen[:, 0], cen[:, 1]) < opening_radius) & (cen[:, 2] < center[2]))
    F = F[keep]
    used = np.unique(F)
    remap = -np.ones(len(V), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return TriangleMesh(V[used], remap[F], name="default pleural stand-in")
