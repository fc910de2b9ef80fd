"""``run_experiment``: one experiment's cells, then its reports in ``out/``: ``<name>.csv`` (a row
per context and run), ``<name>_contexts.json`` (with the executed tips), ``<name>.md`` and the
figures."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from ...utils.io import write_text_atomic
from .cells import cells
from .data import prefetch
from .specs import EXPERIMENTS, SPECS
from .tables import summary

__all__ = ["run_experiment", "COLUMNS"]

#: the columns every experiment writes, before its own (:attr:`ExperimentSpec.columns`)
COLUMNS = ("task", "model", "arch", "n_demos", "run", "dataset_seed", "init", "context_index", "score_m",
           "max_ik_error_m")


def _contexts_json(rows) -> str:
    """Per-context results (executed tips to 0.1 µm), one compact JSON object per line in a list."""
    keep = [{**r, "executed": [[round(v, 7) for v in p] for p in r["executed"]]} for r in rows if "executed" in r]
    return "[\n" + ",\n".join(json.dumps(r, separators=(",", ":")) for r in keep) + "\n]\n"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[3], timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_experiment(exp: str, out: str | Path = "reports", quick: bool = False, progress: bool = True,
                   cache: str | Path | None = None) -> dict[str, Any]:
    """Run one experiment (a name of :data:`~.specs.SPECS`) and write ``out/<exp>.csv``, ``.png``,
    ``.md`` and ``<exp>_contexts.json``. Returns the summary."""
    if exp not in SPECS:
        raise ValueError(f"experiment: expected one of {', '.join(EXPERIMENTS)}, got {exp!r}")
    spec = SPECS[exp]
    budget = spec.budget(quick)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(cache) if cache else out / ".data"
    t0 = time.perf_counter()
    rows = []
    bar = tqdm(desc=f"experiments {exp}", unit=" scores", file=sys.stderr, disable=not progress)
    figures: list = []
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        prefetch(spec.tasks, budget, cache, pool, progress)
        for r in cells(spec, budget, cache, pool, figures):
            rows.append(r)
            bar.update()
    bar.close()
    wall = time.perf_counter() - t0
    shots = None
    if figures:
        from ...evaluation.plots import plot_execution

        shots = plot_execution(figures, out / f"{exp}_execution.png",
                               title="executed on the robot: demonstration, executed curve, backbones")
    cols = list(COLUMNS) + list(spec.columns)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in cols})
    write_text_atomic(out / f"{exp}.csv", buf.getvalue())
    write_text_atomic(out / f"{exp}_contexts.json", _contexts_json(rows))
    summ = summary(rows)
    png = spec.plot(summ, out / f"{exp}.png", spec.title)
    head = [f"# {exp} ({'quick' if quick else 'full'})", "",
            f"`tdcr experiments {exp}{' --quick' if quick else ''}` at commit {_commit()}, {wall:.0f} s wall time; "
            f"{budget.seeds} dataset seeds, {budget.inits} network initialisation(s) per seed.", ""]
    lines = head + spec.report(spec, rows, summ, budget, png, shots, cache)
    write_text_atomic(out / f"{exp}.md", "\n".join(lines) + "\n")
    return {"experiment": exp, "quick": quick, "seconds": wall, "rows": len(rows),
            "summary": {" / ".join(str(x) for x in k if x != ""): v for k, v in summ.items()}}
