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


def graph_names(t) -> set:
    """The names of every autograd node in the graph behind ``t``."""
    names, seen, stack = set(), set(), [t.grad_fn]
    while stack:
        fn = stack.pop()
        if fn is None or id(fn) in seen:
            continue
        seen.add(id(fn))
        names.add(fn.name())
        stack += [f for f, _ in fn.next_functions]
    return names


def random_q(robot, n, seed=0, frac=1.0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_q, generator=g, dtype=torch.float64).to(robot.dtype)
    q = robot.q_lower + (robot.q_upper - robot.q_lower) * u
    q[:, : robot.n_tendons] *= frac
    return q


def assert_fused_fk_matches_eager(robot_file: str, dtype, tol: float, backend) -> TendonRobot:
    """A robot with fused kernels (``backend``) gives the eager FK's results: every output field
    to ``tol`` relative to max(1, |x|) at B = 1 and 37, all converged; the IK's sensitivity
    Jacobian and the gradient of a random linear functional of every differentiable output
    (tip, positions, rotations, strains, lengths) to ``1e3 tol``. Returns the fused robot."""
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    path = ROOT / "configs/robots" / f"{robot_file}.yaml"
    eager = TendonRobot(path, dtype=dtype, backend="eager")
    fast = TendonRobot(path, dtype=dtype, backend=backend)
    for B in (1, 37):
        q = random_q(eager, B, seed=B)
        with torch.no_grad():
            a, b = eager.fk(q), fast.fk(q)
        for f in ("tip", "positions", "rotations", "s", "sigma", "v", "u", "tendon_lengths", "backbone_length"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.shape == y.shape, f
            assert (x - y).abs().max() <= tol * max(1.0, float(x.abs().max())), f
        assert bool(b.converged.all())
    q = random_q(eager, 4, seed=9)
    _, Ja = tip_jacobian_sensitivity(eager, q)
    _, Jb = tip_jacobian_sensitivity(fast, q)
    assert (Ja - Jb).abs().max() <= 1e3 * tol * float(Ja.abs().max())
    q.requires_grad_(True)
    fields = ("tip", "positions", "rotations", "v", "u", "tendon_lengths", "backbone_length")
    ra = eager.fk(q)
    g = torch.Generator().manual_seed(3)
    w = {f: torch.randn(getattr(ra, f).shape, generator=g, dtype=torch.float64).to(dtype) for f in fields}

    def functional(res):
        return sum((getattr(res, f) * w[f]).sum() for f in fields)

    (ga,) = torch.autograd.grad(functional(ra), q)
    (gb,) = torch.autograd.grad(functional(fast.fk(q)), q)
    assert (ga - gb).abs().max() <= 1e3 * tol * float(ga.abs().max()), (ga, gb)
    return fast


def ideal_eight_dataset(root, seed: int = 0, n_train: int = 24, n_test: int = 6):
    """A small eight dataset whose 'demonstrations' are ideal curves of sampled contexts (fast)."""
    from tdcr_torch.demos import DatasetWriter
    from tdcr_torch.tasks import load_task

    task = load_task("eight")
    w = DatasetWriter(root, task, load_robot("paper_plane"))
    g = torch.Generator().manual_seed(seed)
    for split, n in (("train", n_train), ("test", n_test)):
        for k in task.sample_contexts(n, g):
            w.append(t=torch.arange(60, dtype=torch.float64) * 0.05, tip=task.ideal_curve(k, 60),
                     q=torch.zeros(60, 5), context=k, split=split, seed=0)
    return root
