"""``tdcr experiments``: the quick form end to end, the GMR control, bad input."""

import csv
import json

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
    assert {("oracle", ""), ("linear_ols", ""), ("human_train", ""), ("human_held_out", "")} <= models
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
    assert "| eight | oracle |" in md and "table1.png" in md and "best of ten" in md
    assert (tmp_path / "rep" / "table1.png").stat().st_size > 10_000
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
