"""``tdcr experiments table1|fig3|fig5|all|robot|nonlinear|motion [--quick]``: the paper's experiments on the persona
demonstrations, scored by the authors' metrics (:mod:`tdcr_torch.evaluation.metrics`), with
controls, several runs, and reports (CSV, PNG, markdown, per-context JSON) in ``reports/``.

* **table1**: trajectory networks 2×16 … 3×128 on the eight, D = 50, fresh test contexts, with
  the authors' recipe (Adam 0.01, batch 32, 3000 epochs, raw contexts) and this project's
  (standardized contexts and waypoints, Adam 0.003, full batch, 400 epochs: the shipped config).
* **fig3**: ridge, kernel ridge and the network against D ∈ {10, 20, 30, 40, 50} (nested subsets of
  one pool of training demonstrations), with the human band.
* **fig5**: the models on the double sphere and the anatomy (D = 20), each also with the authors'
  context, whose start is the demonstration's recorded first keyframe (``<model> (recorded start)``).
* the three also execute the runs of the first dataset seed as the planner's continuous motion
  (:attr:`~.specs.ExperimentSpec.motion_seeds`; one batch per run, so a run's readings depend on
  nothing else in its cell), scored by :func:`~tdcr_torch.evaluation.metrics.motion_metrics`
  (columns ``motion_*`` and ``body_*``, empty for the other seeds; a table per task in each
  report; the execution figure draws the motion and marks the body's nodes in the tissue).
* **robot** (not one of the paper's; not in ``all``): the trajectory network trained on the tip
  MSE alone against the same network trained through the robot: ``mlp_config``
  (+ L_config), ``mlp_exec`` (+ L_exec) and ``mlp_robot`` (both), with the λ's and IK settings of
  the shipped ``configs/<task>/mlp_robot.yaml``, on the three tasks at D ∈ {10, 20, 50}. Each
  run holds out the last fifth of its D demonstrations and keeps the epoch with the lowest
  validation tip MSE (checked every 20 epochs), the same rule for every variant; scored by the
  authors' metrics and the share of unreachable waypoints (executed IK error above 1 mm).
* **motion** (not one of the paper's; not in ``all``): the trajectory network trained on the tip
  MSE alone (``mlp_tip``) against the same network trained for the whole motion and the body
  (``mlp_motion``: + L_motion + L_body, ``configs/<task>/mlp_motion.yaml``) and the tip-only
  network predicting a denser curve (``mlp_tip_m33``: 33 waypoints, the task's M among them), on the three tasks at
  D = 20 over 5 dataset seeds (the protocols of Fig. 3 and Fig. 5), selected as in **robot**;
  every test context is executed as the planner does, the waypoints (the paper's score) and the
  whole path as a continuous motion, scored by
  :func:`~tdcr_torch.evaluation.metrics.motion_metrics` (the motion's Fréchet to the held-out
  demonstration's recorded path, off-surface distance, body penetration, tip steps) with paired
  per-seed differences.
* **nonlinear** (not one of the paper's; not in ``all``): the models on the ablation line
  (:mod:`tdcr_torch.tasks.ablation`), a task whose context acts nonlinearly, at D ∈ {10, 20, 40},
  with its gate (the ideal keyframes' affine residual against the demonstrations' spread).

Controls in every table: ``oracle`` (the ideal curve's keyframes, executed; ``reference`` on the
eight, where the paper's score puts no floor under it) and ``linear_ols``
(unpenalized affine least squares), and ``gmr`` (Gaussian mixture regression of the waypoints on
the context, the ``gmr`` package of the ``experiments`` extra; components chosen by 5-fold
cross-validation on the training demonstrations; skipped with a note where not installed).
Closed-form models see all D demonstrations (ridge α = 0.01, kernel ridge γ = 10, α = 0.01, the
authors' values; nothing is selected on test contexts). Runs: every cell has one run per dataset
seed (a fresh protocol each; every protocol is made first, two at a time), and the networks
``Budget.inits`` initialisations per seed (1 in the full budget: the seeds are the replicates of
the claims' paired intervals, :mod:`.stats`); within a seed every model meets the same test
contexts.

Every cell's models are requested first; the paper networks of one recipe, architecture and D
train across the dataset seeds as one stacked model
(:func:`tdcr_torch.training.loop.train_ensemble`: the same model class and tip MSE as the
Lightning loop, each member with its own initialisation, batch order and Adam state), a group per
job in two worker processes of one thread each, while the main process executes the cells whose
networks are done; the robot variants train one per job by
:func:`~tdcr_torch.training.loop.train_network`. Every cell's waypoints are executed in one
batched IK call and scored by the task's metric (:meth:`~tdcr_torch.tasks.base.Task.metric`,
with its secondary scores: the eight's position-aware keyframe Fréchet).

The package: :mod:`.specs` (the experiments as data: tasks, models, the D rule, columns, report
and figure; the budgets), :mod:`.data` (the cached protocols), :mod:`.controls` (the model zoo,
the networks, GMR), :mod:`.cells` (one cell loop), :mod:`.report` (CSV, JSON, markdown, figures)
and :mod:`.claims` (the paper's claims and the deviations, ``reports/README.md``), :mod:`.stats`
(paired per-seed differences, their intervals and verdicts).
"""


from .claims import DEVIATIONS, write_claims
from .controls import robot_settings
from .report import run_experiment
from .specs import ARCHS, EXPERIMENTS, FULL, PAPER, QUICK, ROBOT_FULL, ROBOT_QUICK, SPECS, Budget, ExperimentSpec

__all__ = ["run_experiment", "write_claims", "EXPERIMENTS", "PAPER", "SPECS", "ARCHS", "robot_settings", "Budget",
           "ExperimentSpec", "FULL", "QUICK", "ROBOT_FULL", "ROBOT_QUICK", "DEVIATIONS"]
