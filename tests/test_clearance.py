"""The clearance query (Surface.signed_depth / penetration) against closed forms, on a mesh with
a known inside (a box), its gradient against finite differences, the C kernels against the torch
reference, and the body's penetration (tasks/clearance.py) with its margins and tube radius."""

import math

import numpy as np
import pytest
import torch

from tdcr_torch.robot import TendonRobot
from tdcr_torch.tasks.clearance import BodyMargins, body_penetration
from tdcr_torch.tasks.geometry import Plane, Sphere, SphereUnion, TriangleMesh

D = dict(dtype=torch.float64)


def _points(n=200, scale=0.1, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, **D) - 0.5) * 2 * scale


def _box(half=0.05):
    """A closed box of half-width ``half`` about the origin as a cavity (12 triangles)."""
    trimesh = pytest.importorskip("trimesh")
    b = trimesh.creation.box(extents=[2 * half] * 3)
    return TriangleMesh(np.asarray(b.vertices), np.asarray(b.faces), name="box")


def _box_depth(p, half):
    """Closed form: outside the box the distance to it (positive), inside minus the distance to the
    nearest face."""
    a = p.abs() - half
    outside = torch.linalg.vector_norm(a.clamp_min(0), dim=-1)
    inside = a.amax(-1).clamp_max(0)
    return outside + inside


def test_plane_and_sphere_closed_forms():
    p = _points()
    plane = Plane([0.01, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])  # normal = y × z = +x
    assert torch.allclose(plane.signed_depth(p), 0.01 - p[:, 0], atol=1e-15)
    assert torch.equal(plane.signed_depth(p) > 0, plane.contains(p))
    sph = Sphere([0.0, 0.02, 0.0], 0.03)
    want = 0.03 - torch.linalg.vector_norm(p - torch.tensor([0.0, 0.02, 0.0], **D), dim=-1)
    assert torch.allclose(sph.signed_depth(p), want, atol=1e-15)
    assert torch.allclose(sph.penetration(p, radius=0.002), (want + 0.002).clamp_min(0), atol=1e-15)
    other = Sphere([0.0, -0.03, 0.0], 0.02)
    union = SphereUnion([sph, other])
    assert torch.allclose(union.signed_depth(p), torch.maximum(want, other.signed_depth(p)), atol=1e-15)
    assert torch.equal(union.signed_depth(p) > 0, union.contains(p))


@pytest.mark.parametrize("native", [True, False])
def test_mesh_with_known_inside(native):
    half = 0.05
    box = _box(half)
    p = _points(300, 0.09, seed=1)
    got = box.signed_depth(p, native=native)
    assert float((got - _box_depth(p, half)).abs().max()) < 1e-12
    assert torch.equal(got > 0, ~box.contains(p))  # outside the cavity is tissue


def test_mesh_kernels_match_the_torch_reference():
    box = _box()
    p = _points(500, 0.09, seed=2)
    w_c, w_t = box.winding_number(p), box.winding_number(p, native=False)
    assert float((w_c - w_t).abs().max()) < 1e-12
    assert float((box.signed_depth(p) - box.signed_depth(p, native=False)).abs().max()) < 1e-15


def test_clustered_mesh_queries_match_the_exact_ones():
    """The clustered C kernels behind signed_depth on the stand-in pleural anatomy (4708
    triangles): the closest point exactly the brute-force one, the far-field winding number within
    0.02 of the exact sum and on the same side of 1/2 for every point off the surface, and the
    signed depth equal to the torch reference's."""
    from tdcr_torch.tasks import load_task

    m = load_task("pleural").anatomy(1.0)
    lo, hi = m.bounds
    g = torch.Generator().manual_seed(0)
    p = lo + (hi - lo) * (torch.rand(3000, 3, generator=g, **D) * 1.4 - 0.2)
    fast = m._clustered(p)
    if fast is None:
        pytest.skip("no C compiler: the torch path is the only one")
    q1, f1, w1 = fast
    q0, f0 = m.closest_point(p)
    w0 = m.winding_number(p)
    assert float(((q0 - p).norm(dim=-1) - (q1 - p).norm(dim=-1)).abs().max()) < 1e-15
    assert float((w0 - w1).abs().max()) < 0.02
    assert torch.equal(w0.abs() > 0.5, w1.abs() > 0.5)
    sub = p[:300]
    assert float((m.signed_depth(sub) - m.signed_depth(sub, native=False)).abs().max()) < 1e-15


@pytest.mark.parametrize("make", ["plane", "sphere", "union", "mesh"])
def test_gradient_is_the_normal_into_the_tissue(make):
    """The gradient matches central differences, is a unit vector, and penetration's is zero where
    the point is clear."""
    env = {"plane": lambda: Plane([0.01, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
           "sphere": lambda: Sphere([0.0, 0.02, 0.0], 0.03),
           "union": lambda: SphereUnion([Sphere([0.0, 0.02, 0.0], 0.03), Sphere([0.0, -0.03, 0.0], 0.02)]),
           "mesh": lambda: _box(0.05)}[make]()
    p = torch.tensor([[0.07, 0.01, -0.02], [0.013, 0.021, 0.031], [-0.02, -0.01, 0.035], [0.0, 0.08, 0.0],
                      [0.001, 0.015, 0.005]], **D)
    x = p.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(env.signed_depth(x).sum(), x)
    h = 1e-7
    fd = torch.stack([(env.signed_depth(p + h * e) - env.signed_depth(p - h * e)) / (2 * h)
                      for e in torch.eye(3, **D)], -1)
    assert torch.allclose(g, fd, atol=1e-6), (g, fd)
    assert torch.allclose(torch.linalg.vector_norm(g, dim=-1), torch.ones(len(p), **D), atol=1e-9)
    x = p.clone().requires_grad_(True)
    pen = env.penetration(x)
    (gp,) = torch.autograd.grad(pen.sum(), x)
    clear = pen == 0
    assert bool(clear.any()) and bool((~clear).any())
    assert torch.equal(gp[clear], torch.zeros_like(gp[clear]))
    assert torch.allclose(gp[~clear], g[~clear])


def test_body_penetration_margins_and_radius():
    """A straight robot (rest) along +z, its tissue beyond the plane z = 0.1 m: the deepest checked
    node is the last one before the tip margin; the tube adds its radius; a plane the body never
    reaches gives zero, and the depth is differentiable in q."""
    robot = TendonRobot("paper_plane")
    L = robot.length
    q = robot.home((2,))
    env = Plane([0.0, 0.0, 0.1], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])  # normal = y × x = -z: tissue above z = 0.1
    assert torch.allclose(env.normal, torch.tensor([0.0, 0.0, -1.0], **D))
    pen = body_penetration(robot, q, env, radius=0.001, margins=BodyMargins(base=0.01, tip=0.005))
    s = pen.s[0]
    last = s[pen.checked[0]].max()
    assert float(last) <= L - 0.005 + 1e-12 and float(s[pen.checked[0]].min()) >= 0.01 - 1e-12
    assert torch.allclose(pen.centerline, (last - 0.1).expand(2), atol=1e-9)
    assert torch.allclose(pen.tube, pen.centerline + 0.001, atol=1e-12)
    far = Plane([0.0, 0.0, L + 0.01], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    assert float(body_penetration(robot, q, far).centerline.max()) == 0.0
    assert body_penetration(robot, q, far).radius == float(robot.spec.collision_radius or 0.0)
    qg = robot.home((1,))
    qg[0, 0] = 3.0
    qg.requires_grad_(True)
    d = body_penetration(robot, qg, env).centerline.sum()
    (g,) = torch.autograd.grad(d, qg)
    assert bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0
    with pytest.raises(ValueError, match="margins.tip"):
        BodyMargins(tip=-1.0)
    assert math.isfinite(float(pen.centerline[0]))


def test_depth_bound_is_exact_and_spares_queries():
    """The Lipschitz bound of a tracking IK (DepthBound): a row it calls clear is clear by the
    barrier (checked against the query), the rows it returns, their largest depths and its node
    are the full query's, keep_clear gives the same configurations with and without it, and along
    a slow motion most nodes of most steps need no query of the environment."""
    from tdcr_torch.tasks.clearance import ClearanceSettings, DepthBound, _near_rows, body_depths, keep_clear

    robot = TendonRobot("paper_plane")
    trimesh = pytest.importorskip("trimesh")
    b = trimesh.creation.box(extents=[0.24, 0.24, 0.3])
    box = TriangleMesh(np.asarray(b.vertices) + [0.0, 0.0, 0.1], np.asarray(b.faces), name="box")  # a cavity
    g = torch.Generator().manual_seed(2)
    q0 = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(6, robot.n_q, generator=g, **D) * 0.6
    q1 = robot.q_lower + (robot.q_upper - robot.q_lower) * torch.rand(6, robot.n_q, generator=g, **D) * 0.6
    envs = [box] * 6
    settings = ClearanceSettings(barrier=1e-3)
    bound = DepthBound(6)
    calls = {"n": 0}
    real = box.signed_depth

    def counted(p, *a, **k):
        calls["n"] += p.reshape(-1, 3).shape[0]  # nodes queried
        return real(p, *a, **k)

    steps = 40
    for i in range(steps + 1):
        q = q0 + (q1 - q0) * (i / steps)
        box.signed_depth = counted
        near, top, worst = _near_rows(robot, q, envs, settings, bound, None)
        box.signed_depth = real
        _, _, full = body_depths(robot, q, envs, settings)
        want = (full > -settings.barrier).nonzero()[:, 0]
        assert near.tolist() == want.tolist()  # the same rows as the full query
        assert torch.allclose(top, full[want], atol=1e-12)
        assert worst.tolist() == body_penetration(robot, q[want], box).worst.tolist()  # and the same node
    assert int((full > -settings.barrier).sum()) < 6  # some rows are clear ...
    S = robot.fk(q).positions.shape[-2]
    assert calls["n"] < 0.5 * 6 * (steps + 1) * S, calls  # ... and most nodes of their steps asked nothing
    x = robot.fk(q1).tip
    lim = 0.05 * robot.q_span
    a = keep_clear(robot, q1, x, envs, settings, 1e-5, lim)
    b = keep_clear(robot, q1, x, envs, settings, 1e-5, lim, DepthBound(6))
    assert torch.equal(a, b)
