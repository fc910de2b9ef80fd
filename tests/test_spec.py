import math

import pytest
import torch
import yaml

from conftest import ROOT, assert_yaml_error_names, shared_file
from tdcr_torch.robot import TendonRobot, load_robot, robot_from_dict


def _helix_revolutions(spec, i, n=2001):
    """Turns of tendon ``i`` about the backbone from base to tip, from the routing the robot uses
    (tendon position ``D(s)·[sin θ(s), cos θ(s), 0]``, angle unwrapped along a fine grid)."""
    from tdcr_torch.robot.routing import routing

    robot = TendonRobot(spec, backend="eager")
    s = torch.linspace(0, spec.backbone.length, n, dtype=torch.float64)[None]
    r, _ = routing(robot.theta_c, robot.dist_c, s)  # (1, n, N, 3)
    ang = torch.atan2(r[0, :, i, 0], r[0, :, i, 1])
    d = torch.remainder(ang.diff() + math.pi, 2 * math.pi) - math.pi
    return float(d.sum()) / (2 * math.pi)


def test_paper_plane_yaml_values():
    s = load_robot(ROOT / "configs/robots/paper_plane.yaml")
    assert s.n_tendons == 5 and s.n_q == 5 and not s.insertion and not s.rotation
    assert s.backbone.length == 0.2 and s.backbone.outer_radius == 0.01
    assert s.backbone.youngs_modulus == 2.1e6 and s.backbone.poisson_ratio == 0.3
    assert [t.theta for t in s.tendons[3:]] == [(math.pi / 2, 20.0), (-math.pi / 2, -20.0)]
    # the helices wind 0.64 revolutions over the 0.2 m backbone (20 rad/m), measured on the routing
    assert _helix_revolutions(s, 3) == pytest.approx(0.6366, abs=1e-4)
    assert _helix_revolutions(s, 4) == pytest.approx(-0.6366, abs=1e-4)
    assert _helix_revolutions(s, 0) == pytest.approx(0.0, abs=1e-12)


def test_paper_pleural_yaml_values():
    s = load_robot("paper_pleural")
    assert s.n_tendons == 3 and s.insertion and s.rotation and s.n_q == 5
    assert s.q_names == ["tau1", "tau2", "tau3", "insertion", "rotation"]
    assert s.backbone.length == 0.2 and s.tendons[1].theta == (1.571, 50.0)
    assert _helix_revolutions(s, 1) == pytest.approx(1.59, abs=0.01)  # the paper's 1.59 revolutions
    assert s.insertion_range == (0.05, 0.2)


def test_lab_toml_loads_like_yaml():
    lab = load_robot(shared_file("robots/lab_plane_robot.toml"))
    yml = load_robot(ROOT / "configs/robots/paper_plane.yaml")
    assert lab.n_q == yml.n_q == 5
    assert lab.backbone.n_nodes == 41  # length_discretization 0.005 over 0.2 m
    assert lab.collision_radius == pytest.approx(0.015)
    assert lab.tendons[0].min_length == pytest.approx(-0.015)
    q = torch.tensor([[3.0, 0.0, 8.0, 2.0, 5.0]], dtype=torch.float64)
    a, b = TendonRobot(lab).fk(q), TendonRobot(yml).fk(q)
    assert a.positions.shape == b.positions.shape == (1, 41, 3)
    assert torch.allclose(a.positions, b.positions, atol=1e-12)


def test_lab_pleural_toml():
    lab = load_robot(shared_file("robots/lab_pleural_robot.toml"))
    yml = load_robot(ROOT / "configs/robots/paper_pleural.yaml")
    assert lab.n_q == yml.n_q == 5 and lab.insertion and lab.rotation
    assert lab.backbone.length == pytest.approx(0.12)
    assert lab.backbone.n_nodes == round(0.12 / 0.00059) + 1
    q = torch.tensor([[1.0, 0.5, 2.0, 0.1, 0.3]], dtype=torch.float64)
    res = TendonRobot(lab).fk(q)
    assert res.positions.shape == (1, lab.backbone.n_nodes, 3) and bool(res.converged.all())


def _base():
    return yaml.safe_load((ROOT / "configs/robots/paper_plane.yaml").read_text())


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["backbone"].pop("length"), "backbone.length"),
    (lambda d: d["backbone"].update(bogus=1), "backbone.bogus"),
    (lambda d: d["backbone"].update(outer_radius=-0.01), "backbone.outer_radius"),
    (lambda d: d["backbone"].update(youngs_modulus=float("nan")), "backbone.youngs_modulus"),
    (lambda d: d["tendons"][1].update(theta="abc"), "tendons[1].theta"),
    (lambda d: d["tendons"][2].update(max_tension=-1.0), "tendons[2].max_tension"),
    (lambda d: d["tendons"][0].update(distance=[[0.01]]), "tendons[0].distance[0]"),
    (lambda d: d.update(tendons={"a": 1}), "tendons"),
    (lambda d: d["backbone"].update(n_nodes=1), "backbone.n_nodes"),
    (lambda d: d.update(insertion={"enabled": True, "min": 0.1, "max": 0.5}), "insertion"),
])
def test_yaml_validation_names_field_and_file(tmp_path, mutate, field):
    assert_yaml_error_names(tmp_path, _base(), mutate, field, load_robot, "bad_robot.yaml")


def test_toml_validation(tmp_path):
    text = shared_file("robots/lab_plane_robot.toml").read_text().replace("ro = 0.010000000000000000", "ro = -0.01")
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"bad\.toml: field 'backbone_specs\.ro'"):
        load_robot(p)
    p.write_text("[backbone_specs]\nE = 1.0\n")
    with pytest.raises(ValueError, match=r"bad\.toml: field 'tendons'"):
        load_robot(p)


def test_spec_round_trip_and_digest():
    s = load_robot("paper_pleural")
    s2 = robot_from_dict(s.to_dict())
    assert s2 == s and s2.digest() == s.digest()
    assert s.with_nodes(11).digest() != s.digest()
