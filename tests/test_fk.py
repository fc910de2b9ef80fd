import math

import pytest
import torch

from conftest import random_q, shared_file, single_tendon_spec
from tdcr_torch.robot import TendonRobot, robot_from_dict
from tdcr_torch.robot.cosserat_ode import fk_ode


@pytest.mark.parametrize("tau, theta", [(1.0, 0.0), (5.0, 0.0), (15.0, 1.0)])
def test_single_straight_tendon_is_exact_arc(tau, theta):
    spec = single_tendon_spec(theta=theta, n_nodes=201)
    rob = TendonRobot(spec)
    res = rob.fk(torch.tensor([tau], dtype=torch.float64))
    bb = spec.backbone
    EI, EA, d, L = bb.stiffness_bt[0], bb.stiffness_se[2], 0.01, bb.length
    k = tau * d / EI  # material curvature
    v3 = 1 - tau / EA  # axial stretch
    assert res.u.norm(dim=-1).sub(k).abs().max() < 1e-12
    assert res.v[..., 2].sub(v3).abs().max() < 1e-12
    rad = v3 / k
    lateral = rad * (1 - math.cos(k * L))
    # the tendon at D [sin θ, cos θ, 0] pulls the tip towards that direction
    expect = torch.tensor([lateral * math.sin(theta), lateral * math.cos(theta), rad * math.sin(k * L)],
                          dtype=torch.float64)
    assert (res.tip - expect).abs().max() < 1e-9
    assert res.backbone_length.item() == pytest.approx(L * v3, abs=1e-12)


def test_zero_tension_straight(plane, pleural):
    for rob in (plane, pleural):
        q = rob.home()
        if rob.spec.rotation:
            q[-1] = 0.7
        if rob.spec.insertion:
            q[rob.n_tendons] = 0.13
        res = rob.fk(q)
        L = 0.13 if rob.spec.insertion else rob.length
        assert (res.tip - torch.tensor([0, 0, L], dtype=torch.float64)).abs().max() < 1e-15
        # straight tendons have length L; a helix of rate k at distance D has L sqrt(1 + (D k)^2)
        for i, t in enumerate(rob.spec.tendons):
            k = t.theta[1] if len(t.theta) > 1 else 0.0
            assert res.tendon_lengths[i].item() == pytest.approx(L * math.sqrt(1 + (t.distance[0] * k) ** 2), abs=1e-12)
        assert res.u.abs().max() < 1e-15


def test_equal_tension_three_tendons_compresses_straight(plane):
    tau = 7.0
    res = plane.fk(torch.tensor([tau, tau, tau, 0, 0], dtype=torch.float64))
    EA = plane.spec.backbone.stiffness_se[2]
    assert res.tip[:2].abs().max() < 1e-14
    assert res.tip[2].item() == pytest.approx(0.2 * (1 - 3 * tau / EA), abs=1e-14)


@pytest.mark.parametrize("which", ["plane", "pleural"])
def test_local_path_matches_full_ode(which, plane, pleural):
    rob = plane if which == "plane" else pleural
    q = random_q(rob, 4, seed=1)
    if rob.spec.insertion:
        q[0, rob.n_tendons] = rob.spec.insertion_range[0]
    res = rob.fk(q)
    ode = fk_ode(rob, q)
    err = (res.positions - ode["positions"]).norm(dim=-1).max().item()
    assert err <= 1e-6, err
    # orientation and strains agree too
    assert (res.rotations - ode["rotations"]).abs().max() < 1e-6
    assert (res.u - ode["u"]).abs().max() < 1e-6
    assert ode["tip_residual"].max() < 1e-8  # base strains from the local solve satisfy the tip BC


def test_fourth_order_convergence(plane):
    q = torch.tensor([[2.0, 0.0, 15.0, 6.0, 1.0]], dtype=torch.float64)
    fine = fk_ode(plane, q, n_nodes=2)["tip"]
    errs = [(plane.fk(q, n_nodes=S).tip - fine).norm().item() for S in (11, 21, 41)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[0] / errs[1] > 12 and errs[1] / errs[2] > 12  # ~16 for a 4th-order method


def test_batch_equals_loop(pleural):
    q = random_q(pleural, 6, seed=3).reshape(2, 3, -1)
    batched = pleural.fk(q)
    for i in range(2):
        for j in range(3):
            one = pleural.fk(q[i, j])
            assert torch.allclose(batched.positions[i, j], one.positions, atol=1e-14, rtol=0)
            assert torch.allclose(batched.tendon_lengths[i, j], one.tendon_lengths, atol=1e-14, rtol=0)
    # chunking does not change results
    small = pleural.fk(q, chunk_size=1)
    assert torch.allclose(small.tip, batched.tip, atol=1e-14, rtol=0)


def test_float32_close_to_float64(plane):
    r32 = TendonRobot(plane.spec, dtype=torch.float32)
    q = random_q(plane, 16, seed=4)
    a = plane.fk(q).tip
    b = r32.fk(q.float()).tip
    assert b.dtype == torch.float32
    assert (a - b.double()).norm(dim=-1).max() < 2e-6


def test_gradcheck_fk():
    spec = robot_from_dict(dict(
        backbone=dict(length=0.2, outer_radius=0.003, youngs_modulus=2.1e6, poisson_ratio=0.3, n_nodes=6),
        tendons=[dict(theta=[0.0], distance=[0.0025], max_tension=3.5),
                 dict(theta=[1.571, 50.0], distance=[0.0025], max_tension=3.5),
                 dict(theta=[-1.571, -50.0], distance=[0.0025, 0.001], max_tension=3.5)],
        insertion=dict(enabled=True, min=0.05, max=0.2), rotation=dict(enabled=True)))
    rob = TendonRobot(spec)
    q = torch.tensor([[1.0, 0.4, 2.0, 0.15, 0.3], [0.2, 2.5, 0.1, 0.1, -2.0]], dtype=torch.float64,
                     requires_grad=True)
    f = lambda q: (lambda r: (r.tip, r.tendon_lengths, r.rotations[:, -1]))(rob.fk(q))  # noqa: E731
    assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-7)
    g = lambda q: rob.fk(q, grad_mode="unroll").tip  # noqa: E731
    assert torch.autograd.gradgradcheck(g, (q,), eps=1e-6, atol=1e-6)


def test_rucker_matlab_reference():
    import numpy as np

    data = np.genfromtxt(shared_file("data/rucker_matlab_states.csv"), delimiter=",", names=True)
    spec = robot_from_dict(dict(
        backbone=dict(length=0.2, outer_radius=0.01, youngs_modulus=2.1e6, poisson_ratio=0.3, n_nodes=41),
        tendons=[dict(theta=c, distance=[0.01], max_tension=20.0)
                 for c in ([0, 0], [math.pi, 0], [math.pi / 2, 20], [-math.pi / 2, -20])]))
    res = TendonRobot(spec).fk(torch.tensor([2.0, 0.0, 20.0, 2.0], dtype=torch.float64))
    assert np.allclose(res.s.numpy(), data["s"], atol=1e-12)
    p_ref = np.stack([data["p1"], data["p2"], data["p3"]], 1)
    assert np.abs(res.positions.numpy() - p_ref).max() < 11e-6  # the lab's own C++ tolerance
    R_ref = np.stack([data[f"R{i}{j}"] for j in (1, 2, 3) for i in (1, 2, 3)], 1).reshape(-1, 3, 3).transpose(0, 2, 1)
    assert np.abs(res.rotations.numpy() - R_ref).max() < 1e-4
    u_ref = np.stack([data["u1"], data["u2"], data["u3"]], 1)
    v_ref = np.stack([data["v1"], data["v2"], data["v3"]], 1)
    assert np.abs(res.u.numpy() - u_ref).max() < 1e-3 and np.abs(res.v.numpy() - v_ref).max() < 1e-5
    L_ref = np.array([data[f"L{i}"][-1] for i in range(1, 5)])
    assert np.abs(res.tendon_lengths.numpy() - L_ref).max() < 1e-6
    assert abs(res.backbone_length.item() - data["Lb"][-1]) < 1e-6


def test_bad_q_errors(plane):
    with pytest.raises(ValueError, match=r"q: expected shape \(\.\.\., 5\)"):
        plane.fk(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="q: contains NaN"):
        plane.fk(torch.tensor([float("nan"), 0, 0, 0, 0], dtype=torch.float64))
    with pytest.raises(ValueError, match="dtype"):
        plane.fk(torch.zeros(5, dtype=torch.float32))


def test_bad_q_in_a_large_batch_errors_by_column():
    """Past 256 numbers the bounds are read as each column's minimum and maximum: one bad entry
    anywhere in a 300-row batch is found and named, as in a single configuration."""
    plane, pleural = TendonRobot("paper_plane"), TendonRobot("paper_pleural")
    for robot in (plane, pleural):
        q = robot.q_lower + 0.5 * (robot.q_upper - robot.q_lower).expand(300, robot.n_q)
        assert robot.check_q(q) is q and robot.check_q(q.clone().requires_grad_(True)).requires_grad
        for value, match in ((float("nan"), "q: contains NaN or inf"), (float("inf"), "q: contains NaN or inf"),
                             (-1.0, "q: tension tau2 = -1 N outside"), (1e3, "q: tension tau2 = 1000 N outside")):
            bad = q.clone()
            bad[217, 1] = value
            with pytest.raises(ValueError, match=match):
                robot.fk(bad)
    bad = pleural.q_lower + 0.5 * (pleural.q_upper - pleural.q_lower).expand(300, 5).clone()
    bad[5, 3] = 0.0  # no insertion
    with pytest.raises(ValueError, match="q: insertion must lie in"):
        pleural.fk(bad)


def test_tip_load_shooting_matches_beam_theory():
    spec = single_tendon_spec(n_nodes=21)
    rob = TendonRobot(spec)
    F = 1e-3  # N, small: linear (Timoshenko) cantilever theory holds to ~1e-6 relative
    out = fk_ode(rob, torch.zeros(1, 1, dtype=torch.float64), tip_force=torch.tensor([F, 0, 0], dtype=torch.float64),
                 rtol=1e-9, atol=1e-11)
    bb = spec.backbone
    L, EI, GA = bb.length, bb.stiffness_bt[0], bb.stiffness_se[0]
    expect = F * L**3 / (3 * EI) + F * L / GA
    assert out["tip_residual"].max() < 1e-8
    assert out["tip"][0, 0].item() == pytest.approx(expect, rel=2e-3)
    assert abs(out["tip"][0, 1].item()) < 1e-12


def _benchmark_rod(tmp_path):
    """Issue 20's case: a one-segment 0.4 m rod of the Rao et al. 2021 benchmark's backbone (NiTi,
    r = 0.7 mm, E = 54 GPa), three tendons at 10 mm ending at the tip."""
    import yaml

    spec = {"name": "rao_rod", "backbone": {"length": 0.4, "outer_radius": 0.0007, "inner_radius": 0.0,
                                            "youngs_modulus": 54.0e9, "poisson_ratio": 0.3, "n_nodes": 21,
                                            "n_colloc": 16},
            "tendons": [{"theta": [a], "distance": [0.01], "max_tension": 10.0}
                        for a in (0.0, 2.0943951023931953, -2.0943951023931953)],
            "insertion": {"enabled": False}, "rotation": {"enabled": False}}
    p = tmp_path / "rod.yaml"
    p.write_text(yaml.safe_dump(spec))
    return TendonRobot(str(p))


@pytest.mark.slow
def test_loaded_ode_converges_where_it_hung(tmp_path):
    """tau = [2, 1, 0] N with a tip force [0, -0.2, 0.05] N on the benchmark rod: the undamped
    shooting did not return within 400 s; now each Newton step is backtracked and integrations
    are step-bounded, and it converges with the tip condition met."""
    rod = _benchmark_rod(tmp_path)
    q = torch.tensor([[2.0, 1.0, 0.0]], dtype=torch.float64)
    out = fk_ode(rod, q, tip_force=torch.tensor([0.0, -0.2, 0.05], dtype=torch.float64), rtol=1e-8, atol=1e-10,
                 shooting_tol=1e-8)
    assert bool(out["converged"].all()) and out["load_fraction"] == 1.0 and out["message"] == ""
    assert float(out["tip_residual"].max()) < 1e-8
    assert out["tip"][0, 1] < -0.1  # pulled down by the load (0.4 m rod)


def test_loaded_ode_stops_in_bounded_time_with_a_message(tmp_path):
    rod = _benchmark_rod(tmp_path)
    q = torch.tensor([[2.0, 1.0, 0.0]], dtype=torch.float64)
    out = fk_ode(rod, q, tip_force=torch.tensor([0.0, -0.2, 0.05], dtype=torch.float64), rtol=1e-8, atol=1e-10,
                 time_limit_s=1e-3)
    assert not bool(out["converged"].any()) and out["load_fraction"] < 1.0
    assert "time limit" in out["message"] and bool(torch.isfinite(out["tip"]).all())


def test_loaded_ode_with_no_step_budget_gives_up_with_a_message(tmp_path):
    """Every trial integration over its step budget: each is rejected (no blow-up integrated for
    ever), the continuation halves its load step to 1/1024 and stops with a message."""
    rod = _benchmark_rod(tmp_path)
    q = torch.tensor([[2.0, 1.0, 0.0]], dtype=torch.float64)
    out = fk_ode(rod, q, tip_force=torch.tensor([0.0, -0.2, 0.05], dtype=torch.float64), rtol=1e-8, atol=1e-10,
                 max_steps=3)
    assert not bool(out["converged"].any()) and out["load_fraction"] == 0.0
    assert "did not converge" in out["message"] and bool(torch.isfinite(out["tip"]).all())
