"""The backend table (tdcr_torch.robot.backends): names resolve once to one object, again on
.to(), every FK stage goes through it, and second derivatives fall back to the eager backend."""

import pytest
import torch

from tdcr_torch.robot import TendonRobot
from tdcr_torch.robot.backends import AUTO, BACKENDS, Backend, CBackend, EagerBackend, resolve_backend
from tdcr_torch.robot.modes import GradMode

from conftest import ROOT

PLANE = ROOT / "configs/robots/paper_plane.yaml"


def test_names_resolve_to_classes():
    r = TendonRobot(PLANE, backend="eager")
    assert type(r.backend) is EagerBackend and r.backend.name == "eager"
    auto = TendonRobot(PLANE)
    first = next(n for n in AUTO if BACKENDS[n].unavailable(torch.float64, "cpu", auto.n_tendons) is None)
    assert type(auto.backend) is BACKENDS[first]
    with pytest.raises(ValueError, match="^backend: expected one of 'auto', 'eager', 'inductor', 'c', got 'fast'$"):
        resolve_backend("fast", torch.float64, None, 5)


def test_to_resolves_the_backend_again(monkeypatch):
    """'auto' is resolved for the robot's dtype and device at construction and on every .to()."""
    r = TendonRobot(PLANE)
    monkeypatch.setattr(CBackend, "unavailable", classmethod(lambda cls, *a: "no compiler here"))
    r.to(torch.float32)
    assert r.backend.name == "eager" and r.dtype == torch.float32
    with pytest.raises(ValueError, match="^backend: no compiler here$"):
        TendonRobot(PLANE, backend="c")


class _Counting(EagerBackend):
    """The eager backend, counting the calls of each stage."""

    name = "counting"
    calls: dict = {}

    def __getattribute__(self, name):
        if name in ("routing", "strain_solve", "pose_chain", "tendon_speeds", "strain_tangents"):
            _Counting.calls[name] = _Counting.calls.get(name, 0) + 1
        return super().__getattribute__(name)


@pytest.mark.parametrize("robot_name", ["paper_plane", "paper_pleural"])
def test_every_stage_runs_on_the_backend(monkeypatch, robot_name):
    """A backend registered in the table runs every FK stage (one path for all backends) and gives
    the eager results exactly; the sensitivity Jacobian's strain tangents are the backend's too."""
    from tdcr_torch.robot.sensitivity import tip_jacobian_sensitivity

    monkeypatch.setitem(BACKENDS, "counting", _Counting)
    _Counting.calls = {}
    r, ref = TendonRobot(robot_name, backend="counting"), TendonRobot(robot_name, backend="eager")
    q = ref.home((3,))
    q[:, 0] = 2.0
    out, want = r.fk(q), ref.fk(q)
    for k in ("tip", "positions", "tendon_lengths", "u"):
        assert torch.equal(getattr(out, k), getattr(want, k)), k
    tip_jacobian_sensitivity(r, q)
    insertion = r.spec.insertion
    assert _Counting.calls.get("strain_solve") == 2 and _Counting.calls.get("pose_chain") == 2
    assert _Counting.calls.get("tendon_speeds") == 2 and _Counting.calls.get("strain_tangents") == 1
    # the configuration-independent routing of a robot without insertion is computed once by the reference
    assert _Counting.calls.get("routing", 0) == (2 if insertion else 0)


def test_unrolled_gradients_run_eager():
    """A backend without exact higher derivatives hands an FK recording grad_mode='unroll' to the
    eager backend: second derivatives equal the eager robot's."""
    assert isinstance(CBackend().for_graph(True, GradMode.UNROLL), EagerBackend)
    assert isinstance(CBackend().for_graph(False, GradMode.UNROLL), CBackend)
    assert isinstance(CBackend().for_graph(True, GradMode.IMPLICIT), CBackend)
    b = Backend()
    assert b.for_graph(True, GradMode.UNROLL) is b
    if CBackend.unavailable(torch.float64, "cpu", 5) is not None:
        pytest.skip("no C compiler")
    fast, ref = TendonRobot(PLANE, backend="c"), TendonRobot(PLANE, backend="eager")
    hess = []
    for r in (fast, ref):
        q = r.home((1,))
        q[0, :3] = torch.tensor([1.0, 0.5, 0.2], dtype=torch.float64)
        q.requires_grad_(True)
        g, = torch.autograd.grad(r.fk(q, grad_mode="unroll").tip[:, 0].sum(), q, create_graph=True)
        hess.append(torch.autograd.grad(g[0, 0], q)[0])
    assert torch.allclose(hess[0], hess[1], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="^grad_mode: expected one of 'implicit', 'unroll', got 'exact'$"):
        fast.fk(fast.home(), grad_mode="exact")
