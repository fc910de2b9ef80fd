"""The experiments as data: which tasks, models, numbers of demonstrations, columns, report and
figure each has, and the budgets (full and ``--quick``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ...evaluation.plots import plot_score_bars, plot_scores_against_d
from . import controls, tables

__all__ = ["Budget", "ExperimentSpec", "FULL", "QUICK", "ROBOT_FULL", "ROBOT_QUICK", "MOTION_FULL", "MOTION_QUICK",
           "MOTION_COLUMNS", "NONLINEAR_FULL",
           "NONLINEAR_QUICK", "ARCHS", "SPECS", "EXPERIMENTS", "PAPER"]

#: the motion readings (:func:`~tdcr_torch.evaluation.metrics.motion_metrics`) a motion experiment's rows carry
MOTION_COLUMNS = ("motion_frechet_to_demo_m", "motion_off_surface_m", "motion_max_tip_step_m", "motion_max_error_m",
                  "body_penetration_m", "body_penetration_tube_m", "motion_share_penetrating")

ARCHS = ((2, 16), (2, 32), (2, 64), (2, 128), (3, 32), (3, 64), (3, 128))


@dataclass(frozen=True)
class Budget:
    """Dataset seeds, network initialisations per seed, epochs of each recipe, the D grid, the
    training and test demonstrations per task, and Table I's architectures."""

    seeds: int
    inits: int
    authors_epochs: int
    project_epochs: int
    d_grid: tuple[int, ...]
    n_train: dict
    n_test: dict
    archs: tuple


FULL = Budget(10, 1, 3000, 400, (10, 20, 30, 40, 50), {"eight": 50, "double_sphere": 20, "pleural": 20},
              {"eight": 50, "double_sphere": 10, "pleural": 10}, ARCHS)
QUICK = Budget(2, 1, 150, 60, (10, 20), {"eight": 20, "double_sphere": 12, "pleural": 12},
               {"eight": 8, "double_sphere": 4, "pleural": 4}, ((2, 16), (2, 128)))
#: the nonlinear task (the ablation line): D up to its protocol's 40 training demonstrations
NONLINEAR_FULL = Budget(10, 1, 3000, 400, (10, 20, 40), {"ablation": 40}, {"ablation": 20}, ((2, 128),))
NONLINEAR_QUICK = Budget(2, 1, 150, 60, (10,), {"ablation": 12}, {"ablation": 4}, ((2, 128),))
ROBOT_FULL = Budget(5, 1, 0, 400, (10, 20, 50), {"eight": 50, "double_sphere": 50, "pleural": 50},
                    {"eight": 50, "double_sphere": 10, "pleural": 10}, ((2, 128),))
#: the motion experiment: the paper's D = 20 on the protocols of Fig. 3 and Fig. 5 (their caches)
MOTION_FULL = Budget(5, 1, 0, 400, (20,), {"eight": 50, "double_sphere": 20, "pleural": 20},
                     {"eight": 50, "double_sphere": 10, "pleural": 10}, ((2, 128),))
MOTION_QUICK = Budget(2, 1, 0, 40, (10,), {"eight": 12, "double_sphere": 12, "pleural": 12},
                      {"eight": 3, "double_sphere": 3, "pleural": 3}, ((2, 128),))
ROBOT_QUICK = Budget(2, 1, 0, 60, (10,), {"eight": 12, "double_sphere": 12, "pleural": 12},
                     {"eight": 4, "double_sphere": 4, "pleural": 4}, ((2, 128),))


def _d_grid(budget: Budget, task_name: str) -> tuple[int, ...]:
    return budget.d_grid


def _d_protocol(budget: Budget, task_name: str) -> tuple[int, ...]:
    return (budget.n_train[task_name],)


def _archs_budget(budget: Budget) -> tuple:
    return budget.archs


def _archs_default(budget: Budget) -> tuple:
    return ((2, 128),)


@dataclass(frozen=True)
class ExperimentSpec:
    """One experiment.

    Attributes:
        name, title: the CLI name and the figure's title.
        tasks: the tasks, in order.
        models: the model names (:data:`~.controls.ZOO`, ``gmr``, ``mlp_<recipe>``, or the
            robot variants), in the order their rows are written.
        budgets: ``(full, quick)``.
        d_values: ``(budget, task) -> the numbers of training demonstrations D``.
        archs: ``budget -> the networks' (depth, width)``.
        runs: ``(task, train, D, seed, budget, pool, spec) -> [Run]`` (:mod:`.controls`).
        controls: an executed oracle (the ideal keyframes) and the metric's human band beside the models.
        figure_run: ``(model, arch)`` whose first execution (seed 0, largest D) is drawn in 3-D.
        columns: the columns after the shared ones (CSV and per-context JSON).
        plot: ``(summary, path, title) -> png``.
        report: ``(rows, summary, budget, png, shots) -> markdown lines`` (:mod:`.tables`).
        paper: one of the paper's experiments (what ``all`` runs).
        context_starts: the contexts the models see (:data:`~.data.CONTEXT_STARTS`): the nominal
            start, and where listed the authors' recorded one, whose runs are reported beside
            as ``<model> (recorded start)``.
        motion: every run's waypoints are also executed as the planner's continuous motion and
            scored by :func:`~tdcr_torch.evaluation.metrics.motion_metrics` (the columns it names).
        motion_seeds: with ``motion``, only the runs of the first ``motion_seeds`` dataset seeds
            (``None``: every seed); the other rows leave the motion's columns empty.
    """

    name: str
    title: str
    tasks: tuple[str, ...]
    models: tuple[str, ...]
    budgets: tuple[Budget, Budget]
    d_values: Callable
    archs: Callable
    runs: Callable
    controls: bool
    figure_run: tuple | None
    columns: tuple[str, ...]
    plot: Callable
    report: Callable
    paper: bool = True
    context_starts: tuple[str, ...] = ("nominal",)
    motion: bool = False
    motion_seeds: int | None = None

    def budget(self, quick: bool) -> Budget:
        return self.budgets[1 if quick else 0]


_PAPER_MODELS = ("ridge", "kernel_ridge", "mlp_authors", "mlp_project", "linear_ols", "gmr")

SPECS: dict[str, ExperimentSpec] = {s.name: s for s in (
    ExperimentSpec("table1", "Table I", ("eight",), ("mlp_authors", "mlp_project", "linear_ols", "gmr"),
                   (FULL, QUICK), _d_protocol, _archs_budget, controls.paper_runs, True, ("mlp_project", "2x128"),
                   ("position_m", *MOTION_COLUMNS), plot_score_bars, tables.score_table, motion=True, motion_seeds=1),
    ExperimentSpec("fig3", "Fig. 3: error against the number of demonstrations (mean, ± std over runs)", ("eight",),
                   _PAPER_MODELS, (FULL, QUICK), _d_grid, _archs_default, controls.paper_runs, True,
                   ("mlp_project", "2x128"), ("position_m", *MOTION_COLUMNS),
                   lambda summ, path, title: plot_scores_against_d(
                       summ, path, title, ylabel="score (mm): the authors' eight metric",
                       dashed=("reference", "linear_ols"), panel_size=(7, 4.5)),
                   tables.score_table, motion=True, motion_seeds=1),
    ExperimentSpec("fig5", "Fig. 5", ("double_sphere", "pleural"), _PAPER_MODELS, (FULL, QUICK), _d_protocol,
                   _archs_default, controls.paper_runs, True, ("mlp_project", "2x128"), MOTION_COLUMNS, plot_score_bars,
                   tables.score_table, context_starts=("nominal", "recorded"), motion=True, motion_seeds=1),
    ExperimentSpec("nonlinear", "the ablation line: a task whose context acts nonlinearly (mean, ± std over runs)",
                   ("ablation",), _PAPER_MODELS, (NONLINEAR_FULL, NONLINEAR_QUICK), _d_grid, _archs_default,
                   controls.paper_runs, True, ("mlp_project", "2x128"), (),
                   lambda summ, path, title: plot_scores_against_d(
                       summ, path, title, ylabel="score (mm): keyframe Fréchet to the held-out demonstration",
                       dashed=("oracle", "linear_ols"), panel_size=(7, 4.5)),
                   tables.nonlinear_table, paper=False),
    ExperimentSpec("robot", "training through the robot: tip MSE alone vs + L_config / L_exec (mean ± std over runs)",
                   ("eight", "double_sphere", "pleural"), tuple(controls.ROBOT_VARIANTS), (ROBOT_FULL, ROBOT_QUICK),
                   _d_grid, _archs_default, controls.robot_runs, False, None,
                   ("unreachable_share", "train_s", "best_epoch"),
                   lambda summ, path, title: plot_scores_against_d(summ, path, title,
                                                                   models=tuple(controls.ROBOT_VARIANTS)),
                   tables.robot_table, paper=False),
    ExperimentSpec("motion", "the whole motion: tip MSE alone vs + L_motion + L_body, and a denser curve (M = 33)",
                   ("eight", "double_sphere", "pleural"), tuple(controls.MOTION_VARIANTS), (MOTION_FULL, MOTION_QUICK),
                   _d_grid, _archs_default, controls.robot_runs, False, None,
                   ("unreachable_share", "train_s", "best_epoch", "val_tip_mse", *MOTION_COLUMNS),
                   lambda summ, path, title: plot_score_bars(summ, path, title),
                   tables.motion_table, paper=False, motion=True),
)}
EXPERIMENTS = tuple(SPECS)
PAPER = tuple(n for n, s in SPECS.items() if s.paper)  # what ``all`` runs
