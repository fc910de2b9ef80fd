"""Tasks: samplers, ideal curves on their surfaces, reachability by IK, meshes, config errors."""

import math

import numpy as np
import pytest
import torch
import yaml

from conftest import ROOT, assert_yaml_error_names, shared_file
from tdcr_torch.robot import TendonRobot
from tdcr_torch.robot.ik import solve_ik, solve_ik_trajectory
from tdcr_torch.tasks import PleuralTask, TriangleMesh, load_task, parse_transform
from tdcr_torch.tasks.anatomy import default_pleural_mesh


@pytest.fixture(scope="module")
def tasks():
    return {n: load_task(n) for n in ("eight", "double_sphere", "pleural", "ablation")}


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_samplers_stay_in_range(tasks):
    e = tasks["eight"]
    k = e.sample_contexts(500, _gen())
    assert k.shape == (500, 6) and e.context_names == ["p_ref.x", "p_ref.y", "p_ref.z", "w", "h", "bias"]
    c = e.plane.to_plane(k[:, :3])
    assert c[:, 1].abs().max() < 1e-12  # on the plane
    assert c[:, 0].abs().max() <= 0.04 and c[:, 2].abs().max() <= 0.02  # 0.08 x 0.04 rectangle
    assert c[:, 0].abs().max() > 0.039 and c[:, 2].abs().max() > 0.019  # and it is used
    assert k[:, 3:5].min() >= 0.01 and k[:, 3:5].max() <= 0.04 and bool((k[:, 5] == 1).all())

    d = tasks["double_sphere"]
    k = d.sample_contexts(500, _gen())
    c = d.patch.to_plane(k[:, :3])
    assert c[:, 1].abs().max() < 1e-12 and c[:, 0].abs().max() <= 0.02 and c[:, 2].abs().max() <= 0.02
    assert k[:, 3:5].min() >= 0.01 and k[:, 3:5].max() <= 0.03

    p = tasks["pleural"]
    k = p.sample_contexts(60, _gen())
    assert k.shape == (60, 5) and k[:, 3].min() >= 0.5 and k[:, 3].max() <= 1.5
    p0 = torch.tensor(p.start_point, dtype=torch.float64)
    for kk in k[:10]:
        surf = p.environment(kk)
        assert surf.distance(kk[None, :3]).item() < 1e-12  # projected onto the scaled anatomy
        # within the noise box of the scaled nominal start, up to the projection distance
        assert (kk[:3] - kk[3] * p0).abs().max() < 0.01 + 0.01


def test_eight_curve_shape(tasks):
    e = tasks["eight"]
    k = torch.tensor([0.094, 0.01, 0.125, 0.03, 0.02, 1.0], dtype=torch.float64)
    k[:3] = e.plane.from_plane(e.plane.to_plane(k[:3]) * torch.tensor([1.0, 0.0, 1.0]))
    c = e.ideal_curve(k, 401)
    pc = e.plane.to_plane(c) - e.plane.to_plane(k[:3])
    assert e.plane.distance(c).max() < 1e-15
    assert torch.equal(c[0], c[-1]) and (c[0] - k[:3]).norm() < 1e-15  # closed, starts at p_ref
    assert pc[:, 0].max() - pc[:, 0].min() == pytest.approx(0.03, abs=1e-6)  # width w
    assert pc[:, 2].max() - pc[:, 2].min() == pytest.approx(0.02, abs=1e-12)  # height h
    # self-intersecting: the curve passes through p_ref again at u = 1/2
    assert (c[200] - k[:3]).norm() < 1e-12


@pytest.mark.parametrize("name", ["eight", "double_sphere", "pleural", "ablation"])
def test_ideal_curves_lie_on_their_surfaces(tasks, name):
    t = tasks[name]
    k = t.sample_contexts(5, _gen(1))
    for kk in k:
        c = t.ideal_curve(kk, 300)
        assert c.shape == (300, 3)
        assert (c[0] - kk[:3]).norm() < 1e-12
        d = t.environment(kk).distance(c)
        assert d.max() < 1e-9, d.max()  # plane/spheres exact; mesh: projected (tolerance 1 nm)


def test_double_sphere_geometry(tasks):
    d = tasks["double_sphere"]
    k = d.sample_contexts(1, _gen(2))[0]
    s1, s2 = d.spheres(k)
    assert (s2.center - s1.center).norm().item() == pytest.approx(s1.radius + s2.radius, abs=1e-15)  # touching
    c = d.ideal_curve(k, 400)
    on1 = (torch.linalg.vector_norm(c - s1.center, dim=-1) - s1.radius).abs() < 1e-12
    on2 = (torch.linalg.vector_norm(c - s2.center, dim=-1) - s2.radius).abs() < 1e-12
    assert bool((on1 | on2).all()) and on1[:50].all() and on2[-50:].all()  # starts on 1, ends on 2


def _reach(task, contexts, n_points=21):
    robot = TendonRobot(task.robot)
    curves = torch.stack([task.ideal_curve(k, n_points) for k in contexts])
    start = solve_ik(robot, curves[:, 0], restarts=8)
    traj = solve_ik_trajectory(robot, curves[:, 1:], start.q, restarts=8)
    return torch.cat((start.error[:, None], traj.error), 1)


def test_eight_placements_reachable(tasks):
    """Every corner of the context box (start-rectangle corners x largest eight) and random
    contexts: the whole ideal curve is reached by IK to 1e-4 m."""
    e = tasks["eight"]
    ks = []
    for a in (-0.04, 0.04):
        for b in (-0.02, 0.02):
            p = e.plane.from_plane(torch.tensor([a, 0.0, b], dtype=torch.float64))
            ks.append(torch.cat((p, torch.tensor([0.04, 0.04, 1.0], dtype=torch.float64))))
    ks = torch.cat((torch.stack(ks), e.sample_contexts(4, _gen(3))))
    err = _reach(e, ks)
    assert err.max() < 1e-4, err.max(1).values


@pytest.mark.slow
def test_double_sphere_placements_reachable(tasks):
    d = tasks["double_sphere"]
    ks = []
    for r1 in (0.01, 0.03):
        for r2 in (0.01, 0.03):
            for a, b in ((-0.02, -0.02), (0.02, 0.02)):
                p = d.patch.from_plane(torch.tensor([a, 0.0, b], dtype=torch.float64))
                ks.append(torch.cat((p, torch.tensor([r1, r2, 1.0], dtype=torch.float64))))
    ks = torch.cat((torch.stack(ks), d.sample_contexts(4, _gen(4))))
    err = _reach(d, ks, 17)
    assert err.max() < 1e-4, err.max(1).values


@pytest.mark.slow
def test_pleural_placements_reachable(tasks):
    p = tasks["pleural"]
    p0 = torch.tensor(p.start_point, dtype=torch.float64)
    ks = []
    for s in (0.5, 1.5):
        q = p.anatomy(s).project((s * p0)[None])[0]
        ks.append(torch.cat((q, torch.tensor([s, 1.0], dtype=torch.float64))))
    ks = torch.cat((torch.stack(ks), p.sample_contexts(2, _gen(5))))
    err = _reach(p, ks, 13)
    assert err.max() < 1e-4, err.max(1).values


def test_mesh_queries_against_a_sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    mesh = TriangleMesh(m.vertices, m.faces)
    g = torch.Generator().manual_seed(0)
    p = torch.randn(200, 3, generator=g, dtype=torch.float64) * 0.04
    q, n = mesh.closest_point(p)
    r = torch.linalg.vector_norm(p, dim=-1)
    # faceted sphere: the distance matches |p| - R to within the facet sagitta (~1e-4 m)
    assert ((torch.linalg.vector_norm(q - p, dim=-1) - (r - 0.05).abs()).abs() < 2e-4).all()
    # brute-force check against the vertices: the closest point is never farther than the nearest vertex
    dv = torch.cdist(p, mesh.vertices).min(1).values
    assert (torch.linalg.vector_norm(q - p, dim=-1) <= dv + 1e-15).all()
    assert bool((mesh.contains(p) == (r < 0.05)).float().mean() > 0.97)
    # normals point into the enclosed region (the "cavity")
    assert ((n * q).sum(-1) < 0).all()


def test_native_closest_point_equals_torch_reference():
    """The fused C kernel against the chunked torch form on the pleural mesh (4,708 triangles),
    for points inside, outside and on the mesh: the same distances to 1e-15 m and the same points
    to 1e-15 m; the same face (normal) except where two faces are equally close (a shared edge or
    vertex: then the distances tie to 1e-15 m)."""
    from tdcr_torch.tasks.geometry import _kernel

    if _kernel("tdcr_closest_point") is None:
        pytest.skip("no C compiler for the native closest-point kernel")
    mesh = default_pleural_mesh()
    lo, hi = mesh.bounds
    g = torch.Generator().manual_seed(3)
    p = lo - 0.1 * (hi - lo) + 1.2 * (hi - lo) * torch.rand(600, 3, generator=g, dtype=torch.float64)
    p = torch.cat([p, mesh.vertices[:50], mesh.triangles[:50].mean(1)])  # on vertices and faces too
    qa, na = mesh.closest_point(p)
    qb, nb = mesh.closest_point(p, native=False)
    da, db = (qa - p).norm(dim=-1), (qb - p).norm(dim=-1)
    assert (da - db).abs().max() < 1e-15
    assert (qa - qb).abs().max() < 1e-15
    same = (na - nb).abs().amax(-1) < 1e-15  # elsewhere: ties (the distances above agree everywhere)
    assert float(same.float().mean()) > 0.9
    assert qa.shape == p.shape and na.shape == p.shape


def test_open_mesh_inside_outside():
    mesh = default_pleural_mesh()
    assert mesh.contains(torch.tensor([[0.0, 0.0, 0.09], [0.03, 0.0, 0.12]], dtype=torch.float64)).all()
    assert not mesh.contains(torch.tensor([[0.2, 0.0, 0.09], [0.0, 0.0, 0.3]], dtype=torch.float64)).any()
    # the mesh is open at the entry, below the base
    assert mesh.bounds[0, 2] < 0 and not bool(mesh.contains(torch.tensor([[0.0, 0.0, -0.05]], dtype=torch.float64)))


def test_mesh_scale_and_transform(tmp_path):
    import trimesh

    base = default_pleural_mesh()
    mm = trimesh.Trimesh(base.vertices.numpy() * 1000.0, base.faces.numpy(), process=False)  # as 3D Slicer (mm)
    f = tmp_path / "anatomy_mm.stl"
    mm.export(f)
    T = parse_transform([0.01, -0.02, 0.005, 0.1, -0.2, 0.3])
    got = TriangleMesh.from_file(f, scale=0.001, transform=[0.01, -0.02, 0.005, 0.1, -0.2, 0.3])
    want = base.vertices.numpy() @ T[:3, :3].T + T[:3, 3]
    # STL stores float32: ~0.2 m coordinates round to ~1e-8 m
    assert np.abs(np.sort(got.vertices.numpy(), 0) - np.sort(want, 0)).max() < 3e-8
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="mesh_transform"):
        parse_transform([1, 2, 3])
    with pytest.raises(ValueError, match="mesh_scale"):
        TriangleMesh.from_file(f, scale=-1.0)
    with pytest.raises(ValueError, match="not found"):
        TriangleMesh.from_file(tmp_path / "missing.stl")


def test_real_segmented_mesh_works():
    """The lab's patient pleural mesh (open, metres, robot frame): loads, a start is chosen
    automatically where the body stays inside, and diamonds lie on the surface and are reached by IK."""
    path = shared_file("data/pleural_env_mesh.stl")
    task = load_task("pleural", mesh=str(path), start_point=None)
    assert isinstance(task, PleuralTask) and task.start_point is None
    p0 = task.nominal_start()
    assert task.mesh.distance(p0[None]).item() < 1e-9
    k = task.sample_contexts(2, _gen(6))
    k[:, 3] = torch.tensor([0.9, 1.1], dtype=torch.float64)
    k[:, :3] = torch.stack([task.anatomy(float(s)).project((s * p0)[None])[0] for s in k[:, 3]])
    for kk in k:
        assert task.environment(kk).distance(task.ideal_curve(kk, 100)).max() < 1e-9
    err = _reach(task, k, 13)
    assert err.max() < 1e-4, err.max(1).values
    # the start is one the robot reaches with its body inside the cavity (choose_start scores the
    # body's clearance), not only with its tip
    from tdcr_torch.robot import TendonRobot
    from tdcr_torch.robot.ik import solve_ik
    from tdcr_torch.tasks.clearance import ClearanceSettings, body_depths, clearest_start

    robot, st = TendonRobot(task.robot), ClearanceSettings(barrier=0.0)
    r0 = solve_ik(robot, p0[None], restarts=2)
    q = clearest_start(robot, p0[None], r0.q, r0.error, [task.mesh], st, 1e-5, 16, 0)
    assert float(body_depths(robot, q, [task.mesh], st)[2]) < -1e-3  # at least 1 mm inside


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(task="nine"), "task"),
    (lambda d: d.update(size_range=[0.04, 0.01]), "size_range"),
    (lambda d: d.update(p_ref_size=[0.08]), "p_ref_size"),
    (lambda d: d["plane"].update(origin=[0, "x", 0]), "plane.origin[1]"),
    (lambda d: d.update(bogus=1), "bogus"),
    (lambda d: d.update(protocol={"n_train": -1}), "protocol.n_train"),
])
def test_task_config_errors_name_field_and_file(tmp_path, mutate, field):
    d = yaml.safe_load((ROOT / "configs/tasks/eight.yaml").read_text())
    assert_yaml_error_names(tmp_path, d, mutate, field, load_task, "bad_task.yaml")


def test_context_validation(tasks):
    e = tasks["eight"]
    with pytest.raises(ValueError, match="expects 6 numbers"):
        e.ideal_curve(torch.zeros(5, dtype=torch.float64))
    with pytest.raises(ValueError, match="bias"):
        e.ideal_curve(torch.tensor([0.1, 0, 0.1, 0.02, 0.02, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        e.ideal_curve(torch.tensor([0.1, math.nan, 0.1, 0.02, 0.02, 1.0]))


def test_reference_frame_normalizes_size(tasks):
    """Ideal eights of any size map to one reference-scale eight (displacements coincide)."""
    e = tasks["eight"]
    k = e.sample_contexts(4, _gen(7))
    disp = []
    for kk in k:
        r = e.to_reference(kk, e.ideal_curve(kk, 401)[None])[0]  # u = 1/4 is a sample: b = h/2 exactly
        disp.append(r - r[0])
    for d in disp[1:]:
        assert (d - disp[0]).abs().max() < 1e-15
    pc = e.plane.to_plane(disp[0] + e.plane.origin) - e.plane.to_plane(e.plane.origin)
    assert pc[:, 2].max() - pc[:, 2].min() == pytest.approx(1 / 40, abs=1e-12)  # h / (40 h)


def test_ablation_line_geometry(tasks):
    """The ablation line: starts spread over the wall's square about the nominal start, the line
    3 cm long on the wall, leaving p_ref along its heading θ in the tangent frame."""
    a = tasks["ablation"]
    k = a.sample_contexts(40, _gen(6))
    assert k.shape == (40, 5) and a.context_names == ["p_ref.x", "p_ref.y", "p_ref.z", "theta", "bias"]
    assert k[:, 3].min() >= -math.pi and k[:, 3].max() <= math.pi and k[:, 3].max() - k[:, 3].min() > 5.0
    p0 = torch.tensor(a.start_point, dtype=torch.float64)
    assert a.mesh.distance(k[:, :3]).max() < 1e-12
    spread = (k[:, :3] - p0).norm(dim=-1)
    assert spread.max() < 0.03 and spread.max() > 0.012  # several cm of the wall
    for kk in k[:4]:
        c = a.ideal_curve(kk, 400)
        length = float((c[1:] - c[:-1]).norm(dim=-1).sum())
        assert length == pytest.approx(0.03, rel=0.02)
        p, e1, e2, n = a.tangent_frame(kk)
        d = c[20] - c[0]
        d = d - (d @ n) * n
        heading = math.atan2(float(d @ e2), float(d @ e1))
        assert abs(math.remainder(heading - float(kk[3]), 2 * math.pi)) < 0.05


def test_ablation_context_acts_nonlinearly():
    """Issue 21's gate, on a small protocol: the ideal keyframes' affine residual in κ is at
    least three times the demonstrations' own spread (the experiments report it on every seed)."""
    from tdcr_torch.demos import generate, load_dataset
    from tdcr_torch.evaluation.metrics import nonlinearity
    import tempfile
    from pathlib import Path

    task = load_task("ablation")
    with tempfile.TemporaryDirectory() as d:
        generate(task, n=24, seed=0, out=Path(d), split="train")
        demos = load_dataset(Path(d)).split("train")
    K = torch.stack([x.context for x in demos])
    T = torch.stack([x.keyframes(9) for x in demos])
    g = nonlinearity(task, K, T)
    assert 0.001 < g["demo_spread_m"] < 0.006, g
    assert g["ratio"] >= 3.0, g
    # the same statistic is two orders of magnitude smaller for the eight, whose curve is affine in
    # its context (what is left, 0.07 mm, is the arc-length resampling of the keyframes)
    e = load_task("eight")
    Ke = e.sample_contexts(24, _gen(7))
    from tdcr_torch.evaluation.metrics import oracle_keyframes

    ge = nonlinearity(e, Ke, oracle_keyframes(e, Ke, 9))
    assert ge["affine_residual_m"] < 0.01 * g["affine_residual_m"], (ge, g)


@pytest.mark.slow
def test_ablation_placements_reachable(tasks):
    """The corners of the start square, each with the line in four headings, and random
    contexts: the whole line is reached by IK to 1e-4 m."""
    a = tasks["ablation"]
    p0 = torch.tensor(a.start_point, dtype=torch.float64)
    _, e1, e2, _ = a.tangent_frame(torch.cat((p0, torch.tensor([0.0, 1.0], dtype=torch.float64))))
    ks = []
    for u, v in ((-0.015, -0.015), (0.015, 0.015), (-0.015, 0.015), (0.015, -0.015)):
        q = a.mesh.project((p0 + u * e1 + v * e2)[None])[0]
        for th in (0.0, math.pi / 2, math.pi, -math.pi / 2):
            ks.append(torch.cat((q, torch.tensor([th, 1.0], dtype=torch.float64))))
    ks = torch.cat((torch.stack(ks), a.sample_contexts(4, _gen(8))))
    err = _reach(a, ks, 13)
    assert err.max() < 1e-4, err.max(1).values


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(theta_range=[1.0, 0.5]), "theta_range"),
    (lambda d: d.update(length=-0.01), "length"),
    (lambda d: d.update(location_spread=[0.03]), "location_spread"),
    (lambda d: d.update(scale_range=[0.5, 1.5]), "scale_range"),
])
def test_ablation_config_errors_name_field_and_file(tmp_path, mutate, field):
    d = yaml.safe_load((ROOT / "configs/tasks/ablation.yaml").read_text())
    assert_yaml_error_names(tmp_path, d, mutate, field, load_task, "bad_task.yaml")
