"""The human movement model of the scripted demonstrator: each effect with a number, personas,
determinism, and continuity on folded and real anatomy (the real-mesh cases skip without
../shared)."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import SHARED
from tdcr_torch.demos import DemonstratorConfig, ScriptedDemonstrator
from tdcr_torch.demos.analysis import affine_fit, max_step, plane_extent_ratio, speed_curvature_exponent
from tdcr_torch.demos.human import PERSONAS, Persona, curvature, power_law_timing, track
from tdcr_torch.tasks import PleuralTask, TriangleMesh, load_task, parse_transform, resample_polyline

REAL_MESH = SHARED / "data" / "pleural_env_mesh.stl"
PLAIN = Persona("plain", tempo=0.05, noise=0.0, device=False)  # power law only


@pytest.fixture(scope="module")
def eight():
    return load_task("eight")


def _ellipse(a=0.03, b=0.01, n=4000):
    u = torch.linspace(0, 2 * math.pi, n, dtype=torch.float64)
    return torch.stack((a * torch.cos(u), b * torch.sin(u), torch.zeros_like(u)), -1)


def test_power_law_timing_has_the_exponent_it_is_given():
    # an ellipse traced with v = K (k + k0)^-beta: the fitted slope of log v on log k is -beta
    # where k >> k0 (independent check: speed and curvature from the sampled positions)
    path = _ellipse()
    for beta in (1 / 3, 0.25):
        p = replace(PLAIN, beta=beta, ramp_s=0.05, max_speed=1.0)
        frac = power_law_timing(path, torch.zeros(0), p, 0.005)
        dense = resample_polyline(path, 4000)
        f = frac * 3999
        i0 = f.floor().long().clamp(max=3998)
        x = dense[i0] + (f - i0)[:, None] * (dense[i0 + 1] - dense[i0])
        t = torch.arange(len(frac), dtype=torch.float64) * 0.005
        b = speed_curvature_exponent(t, x, smooth_s=0.02, curvature_quantiles=(0.5, 0.98))
        # over the upper half of the curvatures (50-300 /m): k / (k + 5) > 0.9, and the timing sees
        # the curvature smoothed over 1 mm: the slope is -beta to within 10 %
        assert abs(b + beta) < 0.1 * beta, (beta, b)


def test_minimum_jerk_between_via_points():
    # a straight 2 cm segment split at its middle: two minimum-jerk movements, at rest at the via
    path = torch.stack((torch.linspace(0, 0.02, 401, dtype=torch.float64), torch.zeros(401, dtype=torch.float64),
                        torch.zeros(401, dtype=torch.float64)), -1)
    p = replace(PLAIN, ramp_s=2.0)  # long ramps: each half is one minimum-jerk movement
    frac, ends = power_law_timing(path, torch.tensor([0.5], dtype=torch.float64), p, 0.001, via_times=True)
    v = torch.diff(frac) * 0.02 / 0.001
    i_via = int(round(float(ends[0]) / 0.001))
    assert float(v[i_via - 1: i_via + 1].max()) < 1e-3 * float(v.max())  # at rest at the via-point
    half = v[:i_via]
    assert abs(float(half.max() / half.mean()) - 1.875) < 0.02  # peak = 15/8 x mean (minimum jerk)
    assert abs(float(ends[0]) - float(ends[1] - ends[0])) < 1e-9  # symmetric halves


def test_isochrony_and_relative_slowness_of_small_figures(eight):
    d = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=0.0).with_persona("ideal"))
    k = eight.sample_contexts(1, torch.Generator().manual_seed(0))[0]
    small, large = k.clone(), k.clone()
    small[3:5], large[3:5] = 0.015, 0.03
    ts, _ = d.targets(small, 0)
    tl, _ = d.targets(large, 0)
    ratio = float((tl[-1] - 1.0) / (ts[-1] - 1.0))  # minus the 1 s of settling
    # twice the size: duration x 2^(2/3 - 0.2) = 1.38 (power law with K ~ L^0.2), not x 2
    assert 1.25 < ratio < 1.5, ratio


def test_corner_cutting_larger_for_a_small_eight(eight):
    p = PERSONAS["hasty"]
    d = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=0.0, map_distortion=0.0))
    k = eight.sample_contexts(1, torch.Generator().manual_seed(0))[0]
    styled_w = p.scale * math.sqrt(p.aspect)
    cut = {}
    for size in (0.01, 0.04):
        kk = k.clone()
        kk[3:5] = size
        _, x = d.targets(kk, 0, p)
        cut[size] = 1 - plane_extent_ratio(eight, kk, x)[0] / styled_w
    # the lobes' sides are rounded by the hand's dynamics: 10-30 % of a 1 cm eight, < 5 % of a 4 cm one
    assert 0.1 < cut[0.01] < 0.3 and abs(cut[0.04]) < 0.05, cut
    # the ideal persona has no dynamics: no cutting
    _, x = d.targets(k, 0, PERSONAS["ideal"])
    assert abs(plane_extent_ratio(eight, k, x)[0] - 1) < 2e-3


def _similarity(eight, k, x):
    """Scale and tilt (rad) of the least-squares similarity about p_ref mapping the ideal
    keyframes onto the recorded ones, in the plane."""
    ideal = resample_polyline(eight.ideal_curve(k, 600), 40)
    rec = resample_polyline(x, 40)
    a = eight.plane.to_plane(ideal)[:, [0, 2]] - eight.plane.to_plane(k[:3])[[0, 2]]
    b = eight.plane.to_plane(rec)[:, [0, 2]] - eight.plane.to_plane(k[:3])[[0, 2]]
    za, zb = torch.complex(a[:, 0], a[:, 1]), torch.complex(b[:, 0], b[:, 1])
    z = (za.conj() * zb).sum() / (za.conj() * za).sum()
    return float(z.abs()), float(torch.angle(z))


def test_persona_bias_consistent_within_and_different_between(eight):
    k = eight.sample_contexts(20, torch.Generator().manual_seed(2))
    k[:, 3:5] = 0.03  # large eights (little corner cutting), anywhere on the plane
    stats, style = {}, {}
    for name in ("careful", "average", "hasty"):
        # (tremor off: arc-length keyframes of a tremulous path are pulled towards its slow parts,
        # a bias of their own that the keyframe procedure adds, 0.02 in scale and 0.04 rad here)
        d = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=1.0, tremor_rms=0.0).with_persona(name))
        sims = np.array([_similarity(eight, kk, d.targets(kk, 100 + i)[1]) for i, kk in enumerate(k)])
        stats[name] = sims.mean(0), sims.std(0) / math.sqrt(len(k))  # mean and its standard error
        d0 = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=0.0).with_persona(name))
        style[name] = np.array([_similarity(eight, kk, d0.targets(kk, 0)[1]) for kk in k]).mean(0)
    for name, (m, se) in stats.items():
        # the random variation averages out to the persona's deterministic style (its tilt and scale
        # bias with the rotation and shrinking its hand dynamics add), within 3 standard errors
        assert np.all(np.abs(m - style[name]) < np.maximum(3 * se, 1e-3)), (name, m, se, style[name])
        assert se[1] < 0.03, (name, se)  # consistent: 20 demonstrations pin the tilt to 0.03 rad
    for a, b in (("careful", "average"), ("average", "hasty"), ("careful", "hasty")):
        (ma, sa), (mb, sb) = stats[a], stats[b]
        z = np.abs(ma - mb) / np.hypot(sa, sb)
        assert z.max() > 3, (a, b, stats)  # scale or tilt differ by more than 3 standard errors


def test_haptic_mapping_error_grows_from_the_centre(eight):
    on = replace(PLAIN, device=True)
    d = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=0.0, joint_rate=0.0))
    base = eight.sample_contexts(1, torch.Generator().manual_seed(0))[0]
    base[3:5] = 0.01
    err = []
    for off in (0.0, 0.03):  # p_ref at the workspace centre and 3 cm along the plane's width
        k = base.clone()
        k[:3] = eight.plane.origin + off * eight.plane.width
        _, a = d.targets(k, 0, on)
        _, b = d.targets(k, 0, PLAIN)
        err.append(float((a[0] - b[0]).norm()))
    # gamma |p - c| (p - c) with gamma = 0.4 /m: 0 at the centre, 0.36 mm at 3 cm
    assert err[0] < 1e-9 and abs(err[1] - 0.4 * 0.03 ** 2) < 2e-5, err


def test_joint_rate_limit_makes_the_tip_lag(eight):
    k = eight.sample_contexts(2, torch.Generator().manual_seed(0))
    err = {}
    for rate in (0.0, 0.03):
        d = ScriptedDemonstrator(eight, config=DemonstratorConfig(level=0.0, joint_rate=rate, time_scale=0.3,
                                                                  rate_hz=12).with_persona("average"))
        err[rate] = max(float(r.error.max()) for r in d.demonstrate(k, [0, 1], progress=False))
    assert err[0.0] < 1e-4 and err[0.03] > 1e-3, err


def test_tracking_dynamics_step_response():
    # y'' = wn^2 (r - y) - 2 zeta wn y': overshoot exp(-pi zeta / sqrt(1 - zeta^2)) for a step
    p = replace(PLAIN, bandwidth_hz=1.0, damping=0.8)
    r = torch.zeros(600, 3, dtype=torch.float64)
    r[1:, 0] = 1.0
    y = track(r, 0.005, p)
    assert abs(float(y[:, 0].max()) - 1 - math.exp(-math.pi * 0.8 / math.sqrt(1 - 0.64))) < 1e-3
    assert abs(float(y[-1, 0]) - 1) < 1e-3


def test_determinism_per_seed_and_persona_draw(eight):
    d = ScriptedDemonstrator(eight, config=DemonstratorConfig(time_scale=0.3, rate_hz=12))
    k = eight.sample_contexts(1, torch.Generator().manual_seed(0))[0]
    t1, x1 = d.targets(k, 7)
    t2, x2 = d.targets(k, 7)
    assert torch.equal(t1, t2) and torch.equal(x1, x2)
    _, x3 = d.targets(k, 8, d.persona_for(7))
    assert (resample_polyline(x3, 50) - resample_polyline(x1, 50)).abs().max() > 1e-4
    names = [d.persona_for(s).name for s in range(300)]
    assert names == [d.persona_for(s).name for s in range(300)]
    share = {n: names.count(n) / 300 for n in ("careful", "average", "hasty")}
    assert all(0.25 < v < 0.42 for v in share.values()), share  # the equal mix of the task config


def test_affine_fit_matches_numpy():
    g = np.random.default_rng(0)
    K = np.concatenate((g.uniform(size=(30, 4)), np.ones((30, 1))), 1)
    Y = g.normal(size=(30, 5, 3))
    out = affine_fit(torch.from_numpy(K), torch.from_numpy(Y))
    W, *_ = np.linalg.lstsq(K, Y.reshape(30, -1), rcond=None)
    R = (Y.reshape(30, -1) - K @ W).reshape(Y.shape)
    assert abs(out["rms_m"] - np.sqrt((R ** 2).sum(-1).mean())) < 1e-12
    assert abs(out["explained"] - (1 - (R ** 2).sum() / ((Y - Y.mean(0)) ** 2).sum())) < 1e-12
    exact = affine_fit(torch.from_numpy(K), torch.from_numpy((K @ g.normal(size=(5, 15))).reshape(30, 5, 3)))
    assert exact["rms_m"] < 1e-12 and abs(exact["explained"] - 1) < 1e-12


def test_curvature_of_a_circle():
    u = torch.linspace(0, 2 * math.pi, 2000, dtype=torch.float64)
    c = torch.stack((0.02 * torch.cos(u), 0.02 * torch.sin(u), torch.zeros_like(u)), -1)
    k = curvature(c, sigma=1e-3)
    assert abs(float(k[100:-100].mean()) - 50) < 0.5  # 1 / 0.02 m (smoothing at 1 mm barely shrinks it)


# ---------------------------------------------------------------------- continuity on meshes
def folded_mesh(d=0.004, half=0.05, n=40):
    """A thin fold: a lower sheet z = 0 and an upper sheet z = 2d over |y| < half, x in
    [-half, half], joined by a half cylinder of radius d at x = half. Inside the fold (the
    cavity) the medial axis is the plane z = d."""
    xs = np.linspace(-half, half, n)
    ys = np.linspace(-half, half, n)
    ang = np.linspace(-math.pi / 2, math.pi / 2, 13)[1:-1]
    # a strip of x-stations: lower sheet, then the cap, then the upper sheet back
    stations = [(x, 0.0) for x in xs] + [(half + d * math.cos(a), d + d * math.sin(a)) for a in ang] + \
               [(x, 2 * d) for x in xs[::-1]]
    V = np.array([[x, y, z] for (x, z) in stations for y in ys])
    F = []
    m = len(ys)
    for i in range(len(stations) - 1):
        for j in range(m - 1):
            a, b, c, e = i * m + j, i * m + j + 1, (i + 1) * m + j, (i + 1) * m + j + 1
            F += [(a, c, b), (b, c, e)]
    return TriangleMesh(V, np.array(F), name="fold")


def _fold_task(mesh, start):
    task = PleuralTask(mesh=mesh, start_point=start)
    task.config = {"task": "pleural"}
    return task


def test_diamond_on_a_fold_is_continuous_and_keeps_off_the_medial_axis():
    d = 0.004
    m = folded_mesh(d)
    task = _fold_task(m, (0.035, 0.0, 0.0))  # 15 mm from the fold: the diamond (30 mm long) runs onto it
    k = torch.tensor([0.035, 0.0, 0.0, 1.0, 1.0], dtype=torch.float64)
    c = task.ideal_curve(k, 600)
    assert float(m.distance(c).max()) < 1e-12  # on the surface
    assert max_step(c) < 5e-4  # 600 points over ~15 cm: steps of ~0.25 mm, no jumps
    assert float(c[:, 0].max()) > 0.05  # it runs onto the fold's cap
    # the tangent-plane diamond projected by closest point (the old construction) is not drawn on the
    # surface: everything past the fold piles up on the cap
    a, b = task.half_diagonals
    corner = torch.tensor([[0.035 + 2 * a, 0.0, 0.0]], dtype=torch.float64)
    assert float((m.project(corner) - torch.tensor([0.05 + d * math.sqrt(0.5), 0, d * (1 - math.sqrt(0.5))],
                                                   dtype=torch.float64)).abs().max()) < 2e-3
    dem = ScriptedDemonstrator(task, robot=None, config=DemonstratorConfig())
    for seed in range(3):
        _, x = dem.targets(k, seed)
        flat = x[:, 0] < 0.05
        assert max_step(x) < 3e-3 and float(m.distance(x).max()) < 2e-3
        # targets keep to the lower sheet, well clear of the medial axis z = d (where the nearest
        # sheet switches): every query was a small step from the surface
        assert float(x[flat, 2].abs().max()) < 0.25 * d


def _moved_mm(mesh, tmp_path, T):
    """The mesh written in millimetres in another frame: ``T`` maps it back (after scaling)."""
    Ti = np.linalg.inv(T)
    V = (mesh.vertices.numpy() @ Ti[:3, :3].T + Ti[:3, 3]) * 1000.0
    a, b = tmp_path / "m.stl", tmp_path / "mm.stl"
    TriangleMesh(mesh.vertices.numpy(), mesh.faces.numpy()).save(a)
    TriangleMesh(V, mesh.faces.numpy()).save(b)
    return a, b


def test_frame_invariance_on_the_fold(tmp_path):
    T = parse_transform([0.2, -0.1, 0.05, 0.4, -0.7, 1.9])
    a, b = _moved_mm(folded_mesh(), tmp_path, T)
    m1 = TriangleMesh.from_file(a)
    m2 = TriangleMesh.from_file(b, scale=0.001, transform=T)
    t1, t2 = _fold_task(m1, (0.035, 0.0, 0.0)), _fold_task(m2, (0.035, 0.0, 0.0))
    k = torch.tensor([0.035, 0.0, 0.0, 1.0, 1.0], dtype=torch.float64)
    assert float((t1.ideal_curve(k, 600) - t2.ideal_curve(k, 600)).abs().max()) < 1e-6
    cfg = DemonstratorConfig(time_scale=0.5)
    _, x1 = ScriptedDemonstrator(t1, config=cfg).targets(k, 3)
    _, x2 = ScriptedDemonstrator(t2, config=cfg).targets(k, 3)
    assert x1.shape == x2.shape and float((x1 - x2).abs().max()) < 1e-6


def test_stand_in_demonstrations_are_continuous():
    task = load_task("pleural")
    k = task.sample_contexts(6, torch.Generator().manual_seed(3))
    recs = ScriptedDemonstrator(task).demonstrate(k, list(range(6)), progress=False)
    assert max(max_step(r.tip) for r in recs) <= 3e-3
    assert {r.persona for r in recs} <= {"careful", "average", "hasty"}


@pytest.mark.skipif(not REAL_MESH.exists(), reason="needs ../shared (real patient mesh)")
def test_real_mesh_demonstrations_are_continuous_and_frame_invariant(tmp_path):
    T = parse_transform([0.1, 0.2, -0.05, 0.3, 0.5, -1.2])
    a, b = _moved_mm(TriangleMesh.from_file(REAL_MESH), tmp_path, T)
    t1 = load_task("pleural", mesh=str(a), start_point=None)
    t2 = load_task("pleural", mesh=str(b), mesh_scale=0.001, mesh_transform=T.reshape(-1).tolist(), start_point=None)
    k1 = t1.sample_contexts(4, torch.Generator().manual_seed(3))
    k2 = t2.sample_contexts(4, torch.Generator().manual_seed(3))
    assert float((k1 - k2).abs().max()) < 1e-6
    r1 = ScriptedDemonstrator(t1).demonstrate(k1, [0, 1, 2, 3], progress=False)
    r2 = ScriptedDemonstrator(t2).demonstrate(k2, [0, 1, 2, 3], progress=False)
    assert max(max_step(r.tip) for r in r1) <= 3e-3  # a path a hand could trace
    for x, y in zip(r1, r2):
        assert x.tip.shape == y.tip.shape and float((x.tip - y.tip).abs().max()) < 1e-5
    # the config's clearance term keeps the body in the cavity (issue 19), from the start the task
    # chose for its clearance
    from tdcr_torch.robot import TendonRobot
    from tdcr_torch.tasks.clearance import PENETRATION_LIMIT, body_penetration

    assert t1.config["demonstrator"]["clearance_barrier"] == 2e-3
    robot = TendonRobot(t1.robot)
    for r, k in zip(r1, k1):
        assert float(body_penetration(robot, r.q, t1.environment(k)).centerline.max()) <= PENETRATION_LIMIT


def test_generate_records_the_persona_and_show_reports_per_persona(tmp_path):
    from tdcr_torch.apps.report import dataset_summary
    from tdcr_torch.demos import generate, load_dataset

    task = load_task("eight", demonstrator={"time_scale": 0.3, "rate_hz": 12, "personas": {"careful": 1, "hasty": 1}})
    generate(task, n=8, seed=0, out=tmp_path / "d", progress=False)
    generate(task, n=2, seed=1, out=tmp_path / "d", split="test", persona="ideal", progress=False)
    ds = load_dataset(tmp_path / "d")
    names = [d.meta["persona"] for d in ds]
    assert set(names[:8]) == {"careful", "hasty"} and names[8:] == ["ideal", "ideal"]
    assert ds[0].meta["persona_style"]["name"] == names[0]
    out = dataset_summary(tmp_path / "d", png=tmp_path / "fig.png")
    assert set(out["personas"]) == {"all", "careful", "hasty", "ideal"}
    ideal = out["personas"]["ideal"]
    assert ideal["n"] == 2 and ideal["frechet_to_ideal_m"]["max"] < 1.5e-3  # traces the ideal curve
    assert out["personas"]["all"]["affine_explained"] is not None  # 10 demonstrations > 6 context entries + 1
    assert (tmp_path / "fig_personas.png").stat().st_size > 10_000


def test_walk_kernels_match_the_torch_reference():
    from tdcr_torch.tasks.anatomy import default_pleural_mesh

    m = default_pleural_mesh()
    g = torch.Generator().manual_seed(0)
    p = m.vertices[torch.randint(len(m.vertices), (300,), generator=g)] + 0.003 * torch.randn(
        300, 3, generator=g, dtype=torch.float64)
    seed = m.project(p)
    for r in (0.002, 0.02):
        q1, n1 = m.project_near(p, seed, r)
        q2, n2 = m.project_near(p, seed, r, native=False)
        assert float((q1 - q2).abs().max()) < 1e-15 and float((n1 - n2).abs().max()) < 1e-12
    # follow (C) against the same rule in Python: each point near the previous foot, within 2 d + 1e-4
    line = seed[0] + torch.linspace(0, 1, 200, dtype=torch.float64)[:, None] * (seed[1] - seed[0])
    feet = m.follow(line)[0]
    ref = [m.closest_point(line[:1])[0][0]]
    for x in line[1:]:
        ref.append(m.project_near(x[None], ref[-1][None], 2 * float((x - ref[-1]).norm()) + 1e-4, native=False)[0][0])
    assert float((feet - torch.stack(ref)).abs().max()) < 1e-15


def test_the_clustered_walk_equals_the_walk_over_every_triangle():
    """The surface walk by leaves (tdcr_follow_clustered, what Surface.follow runs on a mesh)
    visits only the leaves near each seed and gives the same foot points and triangles, bit for
    bit, as the walk that tests every triangle's sphere (tdcr_follow): on polylines near the
    surface, noisy ones, and ones a centimetre off it (where a step can find no candidate)."""
    import ctypes

    from tdcr_torch.tasks.anatomy import default_pleural_mesh
    from tdcr_torch.tasks.geometry import _kernel

    m = default_pleural_mesh()
    every, clustered = _kernel("tdcr_follow"), _kernel("tdcr_follow_clustered")
    if every is None or clustered is None:
        pytest.skip("no C compiler")
    order, start, a, b, c, lc, lr, cen, rad = m._follow_clusters
    g = torch.Generator().manual_seed(3)
    seed = m.project(m.vertices[torch.randint(len(m.vertices), (40,), generator=g)])
    for k in range(20):
        u, v = seed[k], seed[k + 20]
        line = u + torch.linspace(0, 1, 150, dtype=torch.float64)[:, None] * (v - u)
        line = (line + [0.0, 1e-3, 1e-2][k % 3] * torch.randn(line.shape, generator=g, dtype=torch.float64)).contiguous()
        s0 = (line[0] + 1e-3 * torch.randn(3, generator=g, dtype=torch.float64)).contiguous()
        out = []
        for fn, args in ((every, (m._corners_soa[0], m._corners_soa[1], m._corners_soa[2], m._centers_soa, m._radii)),
                         (clustered, (a, b, c, lr.shape[0], start, lc, lr, cen, rad, order))):
            q = torch.empty_like(line)
            fi = torch.empty(len(line), dtype=torch.int64)
            ptrs = [x if isinstance(x, int) else x.data_ptr() for x in args]
            fn(len(line), len(m.faces), line.data_ptr(), s0.data_ptr(), ctypes.c_double(1e-4), *ptrs, q.data_ptr(),
               fi.data_ptr())
            out.append((q, fi))
        assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1]), k
    # Surface.follow: the walk from the first point's closest point, with or without its normals
    feet, nrm = m.follow(line)
    q0 = m.closest_point(line[:1])[0][0].contiguous()
    q = torch.empty_like(line)
    fi = torch.empty(len(line), dtype=torch.int64)
    every(len(line), len(m.faces), line.data_ptr(), q0.data_ptr(), ctypes.c_double(1e-4), m._corners_soa[0].data_ptr(),
          m._corners_soa[1].data_ptr(), m._corners_soa[2].data_ptr(), m._centers_soa.data_ptr(), m._radii.data_ptr(),
          q.data_ptr(), fi.data_ptr())
    assert torch.equal(feet, q) and torch.equal(nrm, m.smooth_normal(q, fi))
    f2, n2 = m.follow(line, normals=False)
    assert torch.equal(f2, feet) and n2 is None
