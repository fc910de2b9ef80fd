"""The paper's metrics computed the authors' way, and ``tdcr evaluate``."""

import json

import pytest
import torch

from conftest import ROOT, ideal_eight_dataset
from tdcr_torch.cli import main
from tdcr_torch.evaluation.frechet import frechet
from tdcr_torch.evaluation.metrics import (dense_execution, eight_scores, execute_from_rest, keyframe_scores,
                                           reference_displacement)
from tdcr_torch.robot import TendonRobot
from tdcr_torch.robot.ik import solve_ik
from tdcr_torch.tasks import load_task, resample_polyline

CKPT = ROOT / "checkpoints"


@pytest.fixture(scope="module")
def eight():
    return load_task("eight")


def _from_reference(task, k, d):
    """Base-frame points of reference-frame displacements ``d (M, 3)`` for context ``k``."""
    P = task.plane
    axes = torch.stack((P.width, P.normal, P.height))
    scale = torch.stack((40 * k[3], torch.ones((), dtype=torch.float64), 40 * k[4]))
    return k[:3] + ((d @ axes.T) * scale) @ axes


def test_eight_score_known_answers(eight):
    g = torch.Generator().manual_seed(0)
    k = eight.sample_contexts(12, g)
    K = torch.stack([resample_polyline(eight.ideal_curve(kk, 600), 9) for kk in k])
    K = K + 1e-3 * torch.randn(K.shape, generator=g, dtype=torch.float64)  # a little human spread
    dbar = reference_displacement(eight, k, K)
    # d-bar by hand: keyframe displacements from the first, divided by (40 w, 1, 40 h) along the plane axes
    P = eight.plane
    axes = torch.stack((P.width, P.normal, P.height))
    loc = (K - K[:, :1]) @ axes.T / torch.stack((40 * k[:, 3], torch.ones(12, dtype=torch.float64), 40 * k[:, 4]),
                                                -1)[:, None]
    assert float((dbar - (loc @ axes).mean(0)).abs().max()) < 1e-15
    # an executed curve with exactly the mean shape, anywhere, at any size, scores 0
    for kk in eight.sample_contexts(4, g):
        E = _from_reference(eight, kk, dbar) + torch.tensor([0.003, -0.002, 0.001], dtype=torch.float64)
        assert float(eight_scores(eight, kk[None], E[None], dbar)[0]) < 1e-15
    # one keyframe off by 2 mm in the reference frame scores 2 mm (the rest coincide)
    kk = k[0]
    d2 = dbar.clone()
    d2[4] += torch.tensor([0.0, 0.002, 0.0], dtype=torch.float64)  # along the normal: not rescaled
    s = eight_scores(eight, kk[None], _from_reference(eight, kk, d2)[None], dbar)
    assert abs(float(s[0]) - 0.002) < 1e-12


def test_keyframe_score_is_frechet_in_the_robot_frame():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(5, 7, 3, generator=g, dtype=torch.float64)
    assert torch.equal(keyframe_scores(A, A + 0.1), frechet(A, A + 0.1))
    assert float((keyframe_scores(A, A + torch.tensor([0.0, 0.0, 0.01], dtype=torch.float64)) - 0.01).abs().max()) < 1e-12


def test_execution_starts_from_rest_and_warm_starts(plane):
    k = load_task("eight").sample_contexts(3, torch.Generator().manual_seed(0))
    W = torch.stack([resample_polyline(load_task("eight").ideal_curve(kk, 600), 9) for kk in k])
    q, E, err = execute_from_rest(plane, W, restarts=0)
    first = solve_ik(plane, W[:, 0], plane.home((3,)), restarts=0)
    assert float((q[:, 0] - first.q.double()).abs().max()) < 1e-12  # the first waypoint solved from q = 0
    assert float((plane.fk(q.reshape(-1, 5)).tip.reshape(3, 9, 3) - E).abs().max()) < 1e-12  # executed = FK(q)
    second = solve_ik(plane, W[:, 1], q[:, 0], restarts=0)
    assert float((q[:, 1] - second.q.double()).abs().max()) < 1e-12  # each next from the last solution
    dense = dense_execution(plane, load_task("eight"), k, q)
    assert dense["dense"].shape == (3, 8 * 20 + 1, 3)
    assert float((dense["dense"][:, ::20] - E).abs().max()) < 1e-12  # the waypoints' tips lie on the dense curve
    assert (dense["off_surface_m"] >= 0).all() and (dense["dense_frechet_m"] > 0).all()


def test_tdcr_evaluate_end_to_end(tmp_path, capsys):
    data = ideal_eight_dataset(tmp_path / "d")
    out = tmp_path / "ev.json"
    assert main(["evaluate", "--ckpt", str(CKPT / "eight_ridge.ckpt"), "--data", str(data), "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    res = json.loads(out.read_text())
    assert res["metric"] == "eight_reference_frechet" and res["task"] == "eight" and res["model"] == "ridge"
    assert printed["mean"] == res["mean"] and "contexts" not in printed
    assert len(res["contexts"]) == 6
    robot = TendonRobot("paper_plane")
    scores = []
    for c in res["contexts"]:
        assert len(c["waypoints"]) == 9 and len(c["q"]) == 9 and len(c["executed"]) == 9 and len(c["context"]) == 6
        E = torch.tensor(c["executed"], dtype=torch.float64)
        assert float((robot.fk(torch.tensor(c["q"], dtype=torch.float64)).tip - E).abs().max()) < 1e-9
        scores.append(c["score"])
    assert abs(res["mean"] - sum(scores) / len(scores)) < 1e-15
    # ideal curves as demonstrations: the human band is the spread of their arc-length keyframes only
    assert res["human_band"]["train"]["n"] == 24 and res["human_band"]["train"]["mean"] < 2e-3
    # the whole motion: per context its trajectory (FK of its q), its scores; the summary's means
    for c in res["contexts"]:
        tr = c["trajectory"]
        assert len(tr["t"]) == len(tr["q"]) == len(tr["tip"]) > 9
        tip = robot.fk(torch.tensor(tr["q"], dtype=torch.float64)).tip
        assert float((tip - torch.tensor(tr["tip"], dtype=torch.float64)).abs().max()) < 1e-9
        steps = torch.linalg.vector_norm(tip[1:] - tip[:-1], dim=-1).max()
        assert abs(float(steps) - c["motion_max_tip_step_m"]) < 1e-9
        assert c["body_penetration_m"] >= 0 and 0 <= c["motion_share_penetrating"] <= 1
    for k in ("motion_frechet_to_demo_m", "motion_off_surface_m", "body_penetration_m", "body_penetration_tube_m"):
        assert abs(res["motion"][k]["mean"] - sum(c[k] for c in res["contexts"]) / 6) < 1e-12, k


def test_tdcr_evaluate_bad_input(tmp_path, capsys):
    data = ideal_eight_dataset(tmp_path / "d", n_test=0)
    for argv, needle in (
        (["--ckpt", str(CKPT / "pleural_mlp.ckpt"), "--data", str(data)], "--data"),
        (["--ckpt", str(CKPT / "eight_mlp.ckpt"), "--data", str(data)], "--split"),
        (["--ckpt", str(tmp_path / "none.ckpt"), "--data", str(data)], "--ckpt"),
        (["--ckpt", str(CKPT / "eight_mlp.ckpt"), "--data", str(data), "--restarts", "-1"], "--restarts"),
    ):
        assert main(["evaluate", *argv, "--out", str(tmp_path / "x.json")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["evaluate", "--ckpt", str(CKPT / "eight_mlp.ckpt"), "--data", str(data), "--split", "train",
                 "--out", str(blocker / "x.json")]) == 2
    assert "--out" in capsys.readouterr().err


def test_frechet_kernel_matches_torch_form_and_handles_unequal_lengths():
    g = torch.Generator().manual_seed(3)
    P = torch.randn(40, 30, 3, generator=g, dtype=torch.float64).cumsum(1)
    Q = torch.randn(40, 25, 3, generator=g, dtype=torch.float64).cumsum(1)
    assert float((frechet(P, Q) - frechet(P, Q, native=False)).abs().max()) < 1e-12
    pl = torch.randint(1, 31, (40,), generator=g)
    ql = torch.randint(1, 26, (40,), generator=g)
    ragged = frechet(P, Q, pl, ql)
    one_by_one = torch.stack([frechet(P[i, :pl[i]], Q[i, :ql[i]], native=False) for i in range(40)])
    assert float((ragged - one_by_one).abs().max()) < 1e-12
    assert torch.equal(frechet(P[:1, :1], Q[:1, :1]), (P[:1, 0] - Q[:1, 0]).norm(dim=-1))  # one point each
    with pytest.raises(ValueError, match="lengths"):
        frechet(P, Q, torch.zeros(40, dtype=torch.int64))
    sm = pytest.importorskip("similaritymeasures")
    ref = torch.tensor([sm.frechet_dist(P[i, :pl[i]].numpy(), Q[i, :ql[i]].numpy()) for i in range(40)],
                       dtype=torch.float64)
    assert float((ragged - ref).abs().max()) < 1e-12
    # a gradient is needed: the torch form runs (differentiable)
    X = P.clone().requires_grad_()
    frechet(X, Q).sum().backward()
    assert X.grad is not None and float(X.grad.abs().sum()) > 0
