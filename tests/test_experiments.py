"""``tdcr experiments``: the quick form end to end, the GMR control, bad input."""

import csv
import json
import math

import pytest
import torch

from tdcr_torch.apps.experiments import QUICK, run_experiment
from tdcr_torch.apps.experiments.controls import gmr as _gmr
from tdcr_torch.cli import main


def test_table1_quick_end_to_end(tmp_path):
    res = run_experiment("table1", tmp_path / "rep", quick=True, progress=False, cache=tmp_path / "cache")
    rows = list(csv.DictReader((tmp_path / "rep" / "table1.csv").open()))
    assert {"task", "model", "arch", "n_demos", "run", "context_index", "score_m"} <= set(rows[0])
    models = {(r["model"], r["arch"]) for r in rows}
    for recipe in ("mlp_authors", "mlp_project"):
        assert {(recipe, f"{d}x{w}") for d, w in QUICK.archs} <= models
    # the eight's ideal-curve row is a reference, not a floor (issue 21)
    assert {("reference", ""), ("linear_ols", ""), ("human_train", ""), ("human_held_out", "")} <= models
    assert ("oracle", "") not in models
    # the position-aware score beside the paper's: the keyframe Fréchet in the robot frame
    scored = [r for r in rows if not r["model"].startswith("human")]
    assert all(0 < float(r["position_m"]) < 0.2 for r in scored)
    pytest.importorskip("gmr")
    assert ("gmr", "") in models
    # every model meets the same test contexts within a dataset seed, and every run is reported
    n_test = QUICK.n_test["eight"]
    for (m, a) in models - {("human_train", "")}:
        sel = [r for r in rows if r["model"] == m and r["arch"] == a]
        assert len(sel) == QUICK.seeds * max(1, QUICK.inits if m.startswith("mlp") else 1) * n_test, (m, a)
        assert {int(r["context_index"]) for r in sel} == set(range(n_test))
    assert all(0 < float(r["score_m"]) < 0.2 for r in rows)
    per = json.loads((tmp_path / "rep" / "table1_contexts.json").read_text())
    assert len(per[0]["executed"]) == 9 and all(len(p) == 3 for p in per[0]["executed"])
    md = (tmp_path / "rep" / "table1.md").read_text()
    assert "| eight | reference |" in md and "table1.png" in md and "best of ten" in md
    assert "position score (mm)" in md
    assert (tmp_path / "rep" / "table1.png").stat().st_size > 10_000
    # the whole motion (issue 19 §4): the runs of dataset seed 0 also run as the planner's motion
    from tdcr_torch.apps.experiments.specs import MOTION_COLUMNS

    for r in scored:
        if r["dataset_seed"] == "0":
            vals = {c: float(r[c]) for c in MOTION_COLUMNS}
            assert all(math.isfinite(v) and v >= 0 for v in vals.values()), vals
            assert 0 < vals["motion_max_tip_step_m"] < 2.5e-3 and 0 < vals["motion_frechet_to_demo_m"] < 0.2
        else:
            assert all(r[c] == "" for c in MOTION_COLUMNS)
    assert "**The whole motion**" in md and "| eight | 20 | reference |" in md
    assert (tmp_path / "rep" / "table1_execution.png").stat().st_size > 10_000
    assert res["rows"] == len(rows)


def test_gmr_control_finds_the_regimes():
    pytest.importorskip("gmr")
    g = torch.Generator().manual_seed(0)
    x = torch.rand(60, generator=g, dtype=torch.float64)
    K = torch.stack((x, torch.ones_like(x)), -1)
    # two regimes: a kink the affine fit cannot follow
    y = torch.where(x < 0.5, x, 1.0 - x)[:, None, None] * torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64)
    T = y.expand(60, 4, 3) + 1e-3 * torch.randn(60, 4, 3, generator=g, dtype=torch.float64)
    pred = _gmr(K, T, seed=0)
    assert pred.components >= 2
    kt = torch.stack((torch.linspace(0.05, 0.95, 20, dtype=torch.float64), torch.ones(20, dtype=torch.float64)), -1)
    truth = torch.where(kt[:, 0] < 0.5, kt[:, 0], 1 - kt[:, 0])[:, None, None] * torch.tensor([1.0, 2.0, -1.0],
                                                                                            dtype=torch.float64)
    W = torch.linalg.lstsq(K, T.reshape(60, -1)).solution
    ols = (kt @ W).reshape(20, 4, 3)
    assert float((pred(kt) - truth).abs().mean()) < 0.5 * float((ols - truth).abs().mean())


def test_bad_experiment_name(capsys, tmp_path):
    assert main(["experiments", "table9", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "experiment" in err[0]


def test_a_run_scores_the_same_whatever_shares_its_cell():
    """Issue 21: one model's scores in a cell do not depend on the other models executed in the
    same batched IK call (the restarts are a function of each target, not of the batch); nor do
    its whole motion's readings (issue 19: a run's contexts are one batch of the motion)."""
    from tdcr_torch.apps.experiments.cells import _score
    from tdcr_torch.apps.experiments.controls import Run
    from tdcr_torch.apps.experiments.specs import QUICK as budget
    from tdcr_torch.apps.experiments.specs import SPECS
    from tdcr_torch.evaluation.metrics import oracle_keyframes
    from tdcr_torch.robot import TendonRobot
    from tdcr_torch.tasks import load_task

    task = load_task("eight")
    robot = TendonRobot(task.robot)
    g = torch.Generator().manual_seed(0)
    ctx = task.sample_contexts(6, g)
    kf = oracle_keyframes(task, ctx, task.protocol.keyframes)
    # reachable waypoints executed from rest, where about half the first solves stall at the
    # zero-tension bound and take random restarts
    off = kf + 0.002 * torch.randn(kf.shape, generator=g, dtype=torch.float64)
    other = kf + 0.01 * torch.randn(kf.shape, generator=g, dtype=torch.float64)
    from tdcr_torch.apps.experiments.data import Split

    test = Split(ctx, kf, tips=list(kf))  # the ideal keyframes stand in for the recorded paths
    metric = task.metric(ctx, kf)
    base = {"task": "eight", "n_demos": 6, "dataset_seed": 0}
    spec = SPECS["table1"]

    def rows(runs):
        return {(r["model"], r["context_index"]): r for r in _score(spec, budget, task, robot, metric, test, runs, base, None)}

    alone = rows([Run("off", "", 0, lambda x: off)])
    shared = rows([Run("other", "", 0, lambda x: other), Run("off", "", 0, lambda x: off)])
    from tdcr_torch.evaluation.metrics import execute_from_rest

    _, _, err0 = execute_from_rest(robot, off, restarts=0)
    assert bool((err0 > 1e-5).any())  # without restarts some solves miss: the restarts were taken
    from tdcr_torch.apps.experiments.specs import MOTION_COLUMNS

    for key, r in alone.items():
        assert abs(r["score_m"] - shared[key]["score_m"]) <= 1e-9, key
        assert abs(r["position_m"] - shared[key]["position_m"]) <= 1e-9, key
        for c in MOTION_COLUMNS:
            assert r[c] is not None and abs(r[c] - shared[key][c]) <= 1e-9, (key, c)


def test_paired_statistics_against_scipy():
    """The claims' statistics (issue 21): Student-t quantiles, the paired interval (scipy's
    ttest_rel), the trend's slope (numpy's polyfit) and verdicts that follow their intervals."""
    import numpy as np
    from scipy import stats as st

    from tdcr_torch.apps.experiments.stats import Paired, equivalent, paired, t975, trend, verdict

    for df in (1, 2, 4, 9, 29):
        assert t975(df) == pytest.approx(st.t.ppf(0.975, df), abs=1e-3)
    rng = np.random.default_rng(0)
    a, b = rng.normal(5, 1, 10), rng.normal(4, 1, 10)
    p = paired(dict(enumerate(a)), dict(enumerate(b)))
    ci = st.ttest_rel(a, b).confidence_interval(0.95)
    assert p.n == 10 and p.mean == pytest.approx(float(np.mean(a - b)), abs=1e-12)
    assert (p.lo, p.hi) == (pytest.approx(ci.low, abs=2e-3), pytest.approx(ci.high, abs=2e-3))
    # seeds only one model has are left out of the pairing
    assert paired({0: 1.0, 1: 2.0, 7: 9.0}, {0: 0.5, 1: 1.0}).n == 2
    Ds = [10, 20, 40]
    by = {D: {s: 3.0 - 0.5 * np.log2(D) + 0.01 * s for s in range(4)} for D in Ds}
    t = trend(by)
    assert t.mean == pytest.approx(-0.5, abs=1e-12) and t.hi < 0
    assert t.mean == pytest.approx(np.polyfit(np.log2(Ds), [by[D][0] for D in Ds], 1)[0], abs=1e-12)
    neg, pos, straddle = Paired(-1, -2, -0.5, 5), Paired(1, 0.5, 2, 5), Paired(0, -1, 1, 5)
    assert verdict([neg, neg]) == "holds" and verdict([neg, pos]) == "does not hold"
    assert verdict([neg, straddle]) == "inconclusive" and verdict([pos], below=False) == "holds"
    assert equivalent(Paired(0, -0.1, 0.1, 5), 0.2) == "holds" and equivalent(pos, 0.3) == "does not hold"
    assert equivalent(straddle, 0.5) == "inconclusive"


def test_a_cached_protocol_of_another_task_config_is_made_again(tmp_path):
    """The experiments' dataset cache is keyed by task, seed and size; a cached protocol recorded
    under another task config (a changed layout or demonstrator) is not reused."""
    from tdcr_torch.apps.experiments.data import dataset, dataset_dir
    from tdcr_torch.apps.experiments.specs import Budget

    b = Budget(1, 1, 1, 1, (2,), {"eight": 2}, {"eight": 1}, ((2, 16),))
    _, tr, _ = dataset("eight", 0, b, tmp_path)
    path = dataset_dir(tmp_path, "eight", 0, b) / "dataset.json"
    head = json.loads(path.read_text())
    head["task"]["config"]["demonstrator"] = {"level": 0.0}  # as if recorded under another config
    path.write_text(json.dumps(head))
    _, tr2, _ = dataset("eight", 0, b, tmp_path)
    assert json.loads(path.read_text())["task"]["config"].get("demonstrator") != {"level": 0.0}
    assert torch.equal(tr.keyframes, tr2.keyframes)  # made again, the same (seeded) demonstrations


def test_recorded_context_start_beside_the_nominal(tmp_path, monkeypatch):
    """The authors' context variant (issue 21): a model trained and tested with each
    demonstration's recorded first keyframe as κ's start, reported beside the nominal one."""
    import dataclasses

    from tdcr_torch.apps.experiments import specs
    from tdcr_torch.apps.experiments.data import dataset

    task, train, test = dataset("eight", 0, QUICK, tmp_path / "cache")
    assert torch.equal(train.recorded[:, :3], train.keyframes[:, 0])
    assert torch.equal(train.recorded[:, 3:], train.contexts[:, 3:])
    assert not torch.equal(train.recorded, train.contexts)
    assert torch.equal(test.inputs("recorded"), test.recorded) and test.inputs("nominal") is test.contexts
    with pytest.raises(ValueError, match="context_start"):
        test.inputs("measured")
    spec = dataclasses.replace(specs.SPECS["table1"], models=("linear_ols", "mlp_project"),
                               context_starts=("nominal", "recorded"))
    monkeypatch.setitem(specs.SPECS, "table1", spec)
    run_experiment("table1", tmp_path / "rep", quick=True, progress=False, cache=tmp_path / "cache")
    rows = list(csv.DictReader((tmp_path / "rep" / "table1.csv").open()))
    models = {r["model"] for r in rows}
    assert {"linear_ols", "linear_ols (recorded start)", "mlp_project", "mlp_project (recorded start)"} <= models
    by = {(r["model"], r["arch"], r["dataset_seed"], r["context_index"]): float(r["score_m"]) for r in rows}
    diff = [abs(by[("linear_ols (recorded start)", "", s, i)] - by[("linear_ols", "", s, i)])
            for (m, a, s, i) in by if m == "linear_ols"]
    assert max(diff) > 1e-4  # the start the model sees changes what it plans
    assert "(recorded start)" in (tmp_path / "rep" / "table1.md").read_text()


def test_motion_experiment_scores_the_whole_motion(tmp_path, monkeypatch):
    """`tdcr experiments motion` (issue 19 §4, §5), shrunk to one task and seed: the variants train,
    every test context is also executed as the planner's continuous motion, and the rows carry
    the motion's readings (Fréchet to the recorded path, off-surface distance, body penetration,
    tip steps) beside the waypoint score; the report has the paired table."""
    import dataclasses

    from tdcr_torch.apps.experiments import specs
    from tdcr_torch.apps.experiments.specs import MOTION_COLUMNS, Budget

    tiny = Budget(1, 1, 0, 20, (8,), {"double_sphere": 10}, {"double_sphere": 2}, ((2, 128),))
    spec = dataclasses.replace(specs.SPECS["motion"], tasks=("double_sphere",), budgets=(tiny, tiny))
    monkeypatch.setitem(specs.SPECS, "motion", spec)
    run_experiment("motion", tmp_path / "rep", quick=True, progress=False, cache=tmp_path / "cache")
    rows = list(csv.DictReader((tmp_path / "rep" / "motion.csv").open()))
    assert {r["model"] for r in rows} == {"mlp_tip", "mlp_motion", "mlp_tip_m33"} and len(rows) == 6
    per = json.loads((tmp_path / "rep" / "motion_contexts.json").read_text())
    dense = [r for r in per if r["model"] == "mlp_tip_m33"]
    assert len(dense) == 2 and all(len(r["executed"]) == 5 for r in dense)  # scored at 5 keyframes of its 33
    for r in rows:
        vals = {c: float(r[c]) for c in MOTION_COLUMNS}
        assert all(math.isfinite(v) and v >= 0 for v in vals.values()), vals
        assert 0 < vals["motion_max_tip_step_m"] < 2.5e-3 and vals["motion_frechet_to_demo_m"] > 0
    md = (tmp_path / "rep" / "motion.md").read_text()
    assert "Δ mlp_motion − mlp_tip" in md and "motion Fréchet to the demonstration" in md
