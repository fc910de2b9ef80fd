"""One cell loop for every experiment: per task, dataset seed and number of demonstrations D,
the spec's runs are trained, executed on the robot in one batched IK call and scored by the
task's metric; each yields one row per test context."""

from __future__ import annotations

from pathlib import Path

import torch

from ...demos import load_dataset
from ...evaluation.metrics import dense_execution, execute_from_rest, oracle_keyframes
from ...robot import TendonRobot
from .controls import UNREACHABLE_M, NetworkJobs, Run
from .data import dataset, dataset_dir

__all__ = ["cells"]


def cells(spec, budget, cache: Path, pool=None, figures: list | None = None):
    """Yields the result rows (dicts) of experiment ``spec`` under ``budget``; networks train in
    ``pool`` (a process pool) when given; ``figures`` collects the 3-D execution panels.

    Every cell's models are requested first (the networks queue in ``pool``, grouped by
    :class:`~.controls.NetworkJobs`), then the cells are executed and scored D by D, each as
    soon as its networks are trained, while the workers train the later ones."""
    jobs = NetworkJobs(budget, pool)
    plan = []
    for task_name in spec.tasks:
        robot = None
        for seed in range(budget.seeds):
            task, train, test = dataset(task_name, seed, budget, cache)
            robot = robot or TendonRobot(task.robot)
            d_list = spec.d_values(budget, task_name)
            for D in d_list:
                runs = []
                for start in spec.context_starts:  # the authors' recorded start beside the nominal one
                    for r in spec.runs(task, train.seen_as(start), D, seed, budget, jobs, spec):
                        if start != "nominal":
                            r.model, r.start = f"{r.model} ({start} start)", start
                        runs.append(r)
                figure = None
                if figures is not None and spec.figure_run is not None and seed == 0 and D == max(d_list):
                    figure = (figures, dataset_dir(cache, task_name, seed, budget))
                plan.append((task_name, d_list.index(D), seed, task, robot, train, test, D, runs, figure))
    jobs.submit()
    plan.sort(key=lambda c: (spec.tasks.index(c[0]), c[1], c[2]))  # task, D, seed: the order the groups finish
    for task_name, _, seed, task, robot, train, test, D, runs, figure in plan:
        metric = task.metric(train.contexts[:D], train.keyframes[:D])
        base = {"task": task_name, "n_demos": D, "dataset_seed": seed}
        if spec.controls:
            oracle = oracle_keyframes(task, test.contexts, task.protocol.keyframes)
            runs.append(Run(metric.ideal_label, "", 0, lambda x, o=oracle: o))  # oracle (a floor) or reference
            # the human band: the demonstrations scored by the same metric
            for split, s in (metric.human_band(test.contexts, test.keyframes) or {}).items():
                for i, v in enumerate(s.tolist()):
                    yield {"task": task_name, "model": f"human_{split}", "arch": "", "n_demos": D,
                           "run": seed, "dataset_seed": seed, "init": 0, "context_index": i, "score_m": v}
        yield from _score(spec, budget, task, robot, metric, test, runs, base, figure)


def _at_keyframes(w, M: int):
    """A run's waypoints ``(n, m, 3)`` at the task's ``M`` keyframes: all of them, or every
    ``(m − 1) / (M − 1)``-th of a denser curve (:data:`~.controls.DENSE_WAYPOINTS`)."""
    m = w.shape[1]
    if m == M:
        return w
    if (m - 1) % (M - 1):
        raise ValueError(f"waypoints: {m} points do not contain the task's {M} keyframes")
    return w[:, ::(m - 1) // (M - 1)]


def _motion_scores(task, robot, preds: list, q0, contexts, demo_tips) -> tuple[dict, dict]:
    """Per row (runs in order, ``n`` test contexts each) the readings of
    :func:`~tdcr_torch.evaluation.metrics.motion_metrics` for every run's waypoints ``preds[r]
    (n, m_r, 3)`` executed as continuous motions (:func:`~tdcr_torch.planning.motion.execute_motion`,
    the planner's: steps of 1 mm on the surface, the clearance term on) from ``q0 (len(preds) n,
    n_q)``, against the demonstrations' recorded paths ``demo_tips`` (``None``: no Fréchet); and
    the motion of each run's first context, ``{run index: Motion}`` (what its figure draws). One
    batch per run; a context's motion is the one the planner runs for it alone (its path's steps
    are its own), whatever else shares the batch."""
    from ...evaluation.metrics import motion_metrics
    from ...planning.motion import execute_motion

    n = len(contexts)
    envs = [task.environment(k) for k in contexts]
    out: dict = {}
    first: dict = {}
    for i, w in enumerate(preds):
        rows = slice(i * n, (i + 1) * n)
        mo = execute_motion(robot, w, q0[rows], environment=envs)
        for key, v in motion_metrics(task, contexts, mo, demo_tips).items():
            out.setdefault(key, torch.full((len(preds) * n,), float("nan"), dtype=torch.float64))[rows] = v.double()
        first[i] = mo.index(0)
    return out, first


def _score(spec, budget, task, robot, metric, test, runs: list[Run], base: dict, figure):
    """Execute every run's waypoints for the test contexts in one batched IK call, score them and
    yield a row per run and context."""
    n = len(test.contexts)
    preds = [r.predict(test.inputs(r.start)) for r in runs]
    W = torch.cat([_at_keyframes(w, test.keyframes.shape[1]) for w in preds])
    q_all, E_all, err_all = execute_from_rest(robot, W)
    K_all, T_all = test.contexts.repeat(len(runs), 1), test.keyframes.repeat(len(runs), 1, 1)
    s_all = metric(K_all, E_all, T_all)
    extra_all = metric.secondary(K_all, E_all, T_all)
    motions: dict = {}
    if spec.motion and (spec.motion_seeds is None or base["dataset_seed"] < spec.motion_seeds):
        # the whole motion from the first waypoint's configuration, as the planner runs it
        scores, motions = _motion_scores(task, robot, preds, q_all[:, 0], test.contexts, test.tips)
        extra_all.update(scores)
    for r_i, r in enumerate(runs):
        sl = slice(r_i * n, (r_i + 1) * n)
        s, E, err, q = s_all[sl], E_all[sl], err_all[sl], q_all[sl]
        if figure is not None and (r.model, r.arch, r.init) == (*spec.figure_run, 0):
            ds = load_dataset(figure[1])
            dense = dense_execution(robot, task, test.contexts[:1], q[:1])["dense"][0]
            figure[0].append({"task": task, "robot": robot, "context": test.contexts[0],
                              "demo": ds.split("test")[0].tip, "q": q[0], "dense": dense, "motion": motions.get(r_i),
                              "label": f"{task.name}: network {r.arch} (project recipe), D = {base['n_demos']}, "
                                       f"score {1e3 * float(s[0]):.1f} mm"})
        for i in range(n):
            row = {"task": base["task"], "model": r.model, "arch": r.arch, "n_demos": base["n_demos"],
                   "run": base["dataset_seed"] * max(1, budget.inits) + r.init, "dataset_seed": base["dataset_seed"],
                   "init": r.init, "context_index": i, "score_m": float(s[i]), "max_ik_error_m": float(err[i].max())}
            extra = {"unreachable_share": float((err[i] > UNREACHABLE_M).double().mean()), **r.statistics(),
                     **{c: float(v[sl][i]) for c, v in extra_all.items()}}
            row.update({c: extra.get(c) for c in spec.columns})  # None (empty): a reading this row has not
            row["executed"] = E[i].tolist()
            yield row
