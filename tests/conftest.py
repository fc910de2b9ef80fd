import math
from pathlib import Path

import pytest
import torch

from tdcr_torch.robot import TendonRobot, load_robot, robot_from_dict

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def shared_file(rel: str) -> Path:
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"../shared/{rel} not available")
    return p


def assert_yaml_error_names(tmp_path, d, mutate, field, loader, filename):
    """Mutate the config mapping ``d``, write it as ``filename`` and check that ``loader(path)``
    raises a ValueError naming both the field and the file."""
    import yaml

    mutate(d)
    p = tmp_path / filename
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ValueError) as e:
        loader(p)
    assert f"'{field}'" in str(e.value) and filename in str(e.value)


@pytest.fixture(scope="session")
def plane():
    return TendonRobot(load_robot(ROOT / "configs/robots/paper_plane.yaml"))


@pytest.fixture(scope="session")
def pleural():
    return TendonRobot(load_robot(ROOT / "configs/robots/paper_pleural.yaml"))


def single_tendon_spec(d=0.01, n_nodes=21, theta=0.0):
    return robot_from_dict(dict(
        backbone=dict(length=0.2, outer_radius=0.01, youngs_modulus=2.1e6, poisson_ratio=0.3, n_nodes=n_nodes),
        tendons=[dict(theta=[theta], distance=[d], max_tension=20.0)]))


def random_q(robot, n, seed=0, frac=1.0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_q, generator=g, dtype=torch.float64).to(robot.dtype)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * u
    q[:, : robot.n_tendons] *= frac
    return q
