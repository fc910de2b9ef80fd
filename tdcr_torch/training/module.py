"""One LightningModule for every trajectory model.

:class:`TrajectoryLearner` is the *system* (Lightning's style guide: the model is kept apart): it
takes a :class:`~tdcr_torch.models.TrajectoryModel` (or a factory ``(context_dim, n_waypoints) ->
model``, which is what the YAML configs give, so the data module can size it) and owns the
training logic.

* **Closed-form models** (ridge, kernel ridge; ``model.closed_form``) are solved in one place,
  :meth:`TrajectoryLearner.on_fit_start`, on the full training split, before the sanity-check
  validation and before any training step, so every validation sees the solved model. They have
  no optimizer (``configure_optimizers`` returns ``None``); the training epoch only logs the
  training loss. Under a distributed strategy every process solves the same system on the same
  full training split (nothing to synchronize), and the model is not wrapped for gradient
  all-reduce (it has no parameter that takes a gradient:
  :class:`~tdcr_torch.training.cli.ClosedFormDDPStrategy`, chosen by the CLI).
* **The trajectory network** trains with Adam on the MSE of the paper's eq. 4, plus, when
  ``lambda_config`` or ``lambda_exec`` is set, the configuration-space and execution losses
  through the differentiable IK (:mod:`tdcr_torch.training.robot_loss`; ``configs/<task>/
  mlp_robot.yaml``). Manual optimization, so the IK may run inside the step.

Checkpoints are written by :class:`~tdcr_torch.training.checkpoint.TdcrCheckpoint` (``best.ckpt`` on
``val/frechet``, ``last.ckpt`` every epoch). Each carries ``checkpoint["tdcr"]``: the model kind,
its hyperparameters and the :class:`~tdcr_torch.models.record.TaskInfo`, all plain types, so
:func:`tdcr_torch.planning.load_planner` restores it with ``torch.load(weights_only=True)``.

Logged (TensorBoard): ``train/loss`` (the whole objective) and, with the robot terms on,
``train/tip_mse``, ``train/config``, ``train/exec``, ``train/unreachable`` (share of waypoints
the IK misses by more than ``ik.unreachable_tol``) and ``train/ik_error``; ``val/loss``, ``val/frechet`` (predicted waypoints vs
demonstrated keyframes, discrete Fréchet, m); every ``executed_every_n_epochs`` and in the last
epoch ``val/executed_frechet`` and ``val/ik_error`` (the waypoints executed on the robot by
warm-started IK, m); at test the same under ``test/``; the figure ``val/curves``; the
hyperparameters with the final metrics (``val/best_frechet``), no ``hp_metric`` placeholder.
"""

from __future__ import annotations

from typing import Callable

import lightning.pytorch as pl
from lightning.pytorch.cli import OptimizerCallable
import torch
from torch import Tensor

from ..evaluation.frechet import frechet
from ..models import TrajectoryModel, build_model
from ..models.record import CHECKPOINT_FORMAT, TaskInfo, check_checkpoint

__all__ = ["TrajectoryLearner"]


class TrajectoryLearner(pl.LightningModule):
    """Args:
        model: a :class:`TrajectoryModel`, or a factory called as ``model(context_dim, n_waypoints)``
            (the configs' ``model.model: {class_path: LinearRidge, init_args: {alpha: 0.01}}``).
        lr, weight_decay: Adam settings (trainable models only).
        optimizer: another optimizer for the network, ``params -> Optimizer`` (in YAML
            ``model.optimizer: {class_path: torch.optim.SGD, init_args: {lr: 0.01}}``; ``lr`` and
            ``weight_decay`` then do not apply); ignored by closed-form models. Not saved in the
            checkpoint's hyperparameters (plain types only).
        executed_every_n_epochs: evaluate executed curves (IK on the robot) every N epochs
            (0: only in the last epoch of fitting; always at test).
        validate_executed: ``False`` skips executed curves during fitting altogether (sweeps).
        lambda_config, lambda_exec: weights of the configuration-space and execution losses
            (:mod:`tdcr_torch.training.robot_loss`; 0 = the tip MSE alone). Networks only.
        lambda_motion, lambda_body: weights of the whole motion's and the body's losses (the same
            module; they read the training demonstrations' recorded paths and their task's
            environments), ``motion_points``: the points L_motion puts between waypoints.
        ik: the differentiable IK's settings for those losses (``mode``, ``warm_start``, ``tol``,
            ``max_iter``, ``steps``, ``every_n_steps``, ``unreachable_tol``; see
            :class:`~tdcr_torch.training.robot_loss.IKSettings`).
        context_dim, n_waypoints, task_info: set from the data module (linked by the CLI).
    """

    def __init__(self, model: TrajectoryModel | Callable[[int, int], TrajectoryModel], lr: float = 1e-3,
                 weight_decay: float = 0.0, executed_every_n_epochs: int = 0, validate_executed: bool = True,
                 lambda_config: float = 0.0, lambda_exec: float = 0.0, ik: dict | None = None,
                 lambda_motion: float = 0.0, lambda_body: float = 0.0, motion_points: int = 2,
                 context_dim: int | None = None, n_waypoints: int | None = None,
                 task_info: TaskInfo | dict | None = None, optimizer: OptimizerCallable | None = None):
        super().__init__()
        if not isinstance(model, TrajectoryModel):
            if context_dim is None or n_waypoints is None:
                raise ValueError("model: a model factory needs context_dim and n_waypoints (from the data)")
            model = model(int(context_dim), int(n_waypoints))
        if not isinstance(model, TrajectoryModel):
            raise ValueError(f"model: expected a TrajectoryModel, got {type(model).__name__}")
        if not lr > 0 or not weight_decay >= 0 or executed_every_n_epochs < 0:
            raise ValueError(f"lr > 0, weight_decay >= 0 and executed_every_n_epochs >= 0 required, got {lr}, "
                             f"{weight_decay}, {executed_every_n_epochs}")
        from .robot_loss import IKSettings, check_weights

        check_weights(lambda_config, lambda_exec, lambda_motion, lambda_body)
        if (lambda_config or lambda_exec or lambda_motion or lambda_body) and model.closed_form:
            raise ValueError(f"lambda_config, lambda_exec, lambda_motion, lambda_body: the robot losses train networks; "
                             f"{type(model).__name__} is solved in closed form")
        if isinstance(motion_points, bool) or not isinstance(motion_points, int) or motion_points < 0:
            raise ValueError(f"motion_points: must be an integer >= 0, got {motion_points!r}")
        self._ik = IKSettings.from_dict(ik, "ik")
        self.model = model
        self._objective = None
        self._term_sums: dict = {}
        self.task_info = None if task_info is None else TaskInfo.from_dict(task_info, "task_info")
        self._optimizer = optimizer
        self.save_hyperparameters(ignore=["model", "task_info", "optimizer"])
        self.hparams.update(context_dim=model.context_dim, n_waypoints=model.n_waypoints)
        self.automatic_optimization = False
        self._robot = None
        self._best_val = float("inf")

    # ------------------------------------------------------------------ helpers
    @property
    def kind(self) -> str:
        return self.model.kind

    @property
    def closed_form(self) -> bool:
        return self.model.closed_form

    def forward(self, kappa: Tensor) -> Tensor:
        return self.model(kappa)

    def _loss(self, pred: Tensor, target: Tensor) -> Tensor:
        from .robot_loss import tip_mse

        return tip_mse(pred, target)

    def robot(self):
        if self._robot is None:
            from ..robot import TendonRobot, robot_from_dict

            if self.task_info is None:
                raise ValueError("task_info: no robot recorded; cannot execute curves")
            self._robot = TendonRobot(robot_from_dict(self.task_info.robot, "checkpoint"))
        return self._robot

    def execute(self, waypoints: Tensor) -> Tensor:
        """Executed tip positions ``(B, M, 3)``: bounded IK along the waypoints, warm-started."""
        from ..planning.execute import execute_waypoints

        return execute_waypoints(self.robot(), waypoints.cpu())[1]

    # ------------------------------------------------------------------ fit
    def on_fit_start(self) -> None:
        """The one place where a closed-form model is solved (or a network's scaling is set)."""
        dm = self.trainer.datamodule
        X, T = dm.train_data
        if self.closed_form:
            self.model.fit(X.to(self.device), T.to(self.device))
        else:
            self.model.set_scaling(X.to(self.device), T.to(self.device))
            self._objective = self.objective(getattr(dm, "train_q", None), getattr(dm, "train_demos", None), X)

    def objective(self, train_q=None, train_demos=None, train_contexts=None):
        """The training objective (:class:`~tdcr_torch.training.robot_loss.RobotObjective`; the
        robot is built only when a robot term is on). L_motion reads ``train_demos``' recorded
        paths, L_body the environments of the checkpoint's task at ``train_contexts``."""
        from .robot_loss import RobotObjective

        h = self.hparams
        lm, lb = h.get("lambda_motion", 0.0), h.get("lambda_body", 0.0)
        on = h.lambda_config > 0 or h.lambda_exec > 0 or lm > 0 or lb > 0
        k = int(h.get("motion_points", 2))
        paths = envs = None
        if lm > 0:
            if not train_demos:
                raise ValueError("lambda_motion: needs the training demonstrations (a DemoDataModule)")
            M = self.model.n_waypoints
            paths = torch.stack([d.keyframes((M - 1) * (k + 1) + 1) for d in train_demos])
        if lb > 0 or (lm > 0 and self.task_info is not None and self.task_info.task_config):
            from ..tasks import task_from_dict  # the body's tissue; the surface the motion lies on

            if self.task_info is None or not self.task_info.task_config or train_contexts is None:
                raise ValueError("lambda_body: needs the task's config and the training contexts (from the data)")
            task = task_from_dict(self.task_info.task_config, "task_info.task_config")
            envs = [task.environment(c) for c in task.check_context(train_contexts.double().cpu())]
        return RobotObjective(self.robot() if on else None, h.lambda_config, h.lambda_exec, self._ik,
                              train_q if on else None, lambda_motion=lm, lambda_body=lb, motion_points=k,
                              train_paths=paths, train_envs=envs)

    def configure_optimizers(self):
        """``optimizer(params)`` when one is given, else Adam with ``lr`` and ``weight_decay``;
        none for a closed-form model."""
        params = [p for p in self.parameters() if p.requires_grad]
        if self.closed_form or not params:
            return None
        if self._optimizer is not None:
            return self._optimizer(params)
        return torch.optim.Adam(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    def training_step(self, batch, batch_idx):
        X, T = batch[0], batch[1]
        terms = {}
        if self.closed_form:
            with torch.no_grad():
                loss = self._loss(self.model(X), T)
        else:
            if self._objective is None:
                self._objective = self.objective()
            opt = self.optimizers()
            opt.zero_grad()
            Q, idx = (batch[2], batch[3]) if len(batch) > 3 else (None, None)
            with self._net_threads(len(X)):  # the network's own operations: one thread when small
                pred = self.model(X)
            terms = self._objective(pred, T, Q, idx)  # the IK chooses its own threads
            loss = terms.pop("loss")
            with self._net_threads(len(X)):
                self.manual_backward(loss)
                opt.step()
        self.log("train/loss", loss.float(), prog_bar=True, on_epoch=True, on_step=False, batch_size=len(X),
                 sync_dist=True)
        if terms and self._objective.active:  # summed here, logged once per epoch (on_train_epoch_end)
            n = len(X)
            for k, v in terms.items():
                s, c = self._term_sums.get(k, (0.0, 0))
                self._term_sums[k] = (s + v.detach().double().cpu() * n, c + n)
        return loss

    def _net_threads(self, batch: int):
        """:func:`~tdcr_torch.utils.threads.threads_for` sized by the network's work (batch ×
        activations): a small network's many tiny operations on two OpenMP threads wait for a
        descheduled thread when another process holds a core."""
        from ..utils.threads import threads_for

        width = sum(p.shape[0] for p in self.model.parameters() if p.ndim == 2)
        return threads_for(batch * width)

    def on_train_epoch_start(self) -> None:
        self._term_sums = {}

    def on_train_epoch_end(self) -> None:
        """The robot terms' epoch means, reduced over processes as one tensor and written in one
        logger call (one ``self.log`` per key and step would cost a noticeable share of a small
        network's training step)."""
        sums = getattr(self, "_term_sums", None)
        if not sums or self.logger is None:
            return
        keys = sorted(sums)
        v = torch.stack([torch.stack((sums[k][0].reshape(()), torch.tensor(float(sums[k][1]), dtype=torch.float64)))
                         for k in keys]).to(self.device)
        v = self.trainer.strategy.reduce(v, reduce_op="sum")
        means = (v[:, 0] / v[:, 1].clamp_min(1)).tolist()
        self.logger.log_metrics({f"train/{k}": m for k, m in zip(keys, means)}, step=self.global_step)

    def _eval(self, batch, prefix: str, executed: bool):
        X, T = batch[0], batch[1]
        with self._net_threads(len(X)):
            pred = self.model(X)
        n = len(X)
        self.log(f"{prefix}/loss", self._loss(pred, T).float(), prog_bar=True, batch_size=n, sync_dist=True)
        fr = frechet(pred.double(), T.double()).mean()
        self.log(f"{prefix}/frechet", fr.float(), prog_bar=True, batch_size=n, sync_dist=True)
        if executed:
            ex = self.execute(pred)
            self.log(f"{prefix}/executed_frechet", frechet(ex, T.double().cpu()).mean().float(), batch_size=n,
                     sync_dist=True)
            self.log(f"{prefix}/ik_error", (ex - pred.double().cpu()).norm(dim=-1).max().float(), batch_size=n,
                     sync_dist=True, reduce_fx="max")
        return pred

    def _executed_now(self) -> bool:
        N = self.hparams.executed_every_n_epochs
        if self.trainer.sanity_checking or not self.hparams.validate_executed:
            return False
        last = self.current_epoch + 1 >= (self.trainer.max_epochs or 1)
        return last or (N > 0 and (self.current_epoch + 1) % N == 0)

    def validation_step(self, batch, batch_idx):
        ex = self._executed_now()
        pred = self._eval(batch, "val", ex)
        if batch_idx == 0 and ex and not self.trainer.sanity_checking:
            self._log_figure(batch[0], pred, batch[1])

    def on_validation_epoch_end(self) -> None:
        v = self.trainer.callback_metrics.get("val/frechet")
        if v is not None and not self.trainer.sanity_checking:
            self._best_val = min(self._best_val, float(v))

    def test_step(self, batch, batch_idx):
        self._eval(batch, "test", True)

    def predict_step(self, batch, batch_idx):
        return self.model(batch[0])

    def on_fit_end(self) -> None:
        logger = self.logger
        if logger is None:
            return
        metrics = {k: float(v) for k, v in self.trainer.callback_metrics.items() if k.startswith(("val/", "train/"))}
        metrics["val/best_frechet"] = self._best_val
        hp = {**{k: v for k, v in self.hparams.items() if v is not None}, "model": self.kind,
              **{f"model.{k}": v for k, v in self.model.hparams().items() if v is not None},
              "task": self.task_info.task if self.task_info else "?"}
        try:
            logger.log_hyperparams(hp, metrics)
        except TypeError:  # loggers without a metrics argument
            logger.log_hyperparams(hp)

    def _log_figure(self, X, pred, T) -> None:
        exp = getattr(self.logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_figure"):
            return
        from ..evaluation.plots import curves_figure

        fig = curves_figure(pred[:3].detach().double().cpu(), T[:3].double().cpu(),
                            title=f"{self.kind}: predicted vs demonstrated (epoch {self.current_epoch})")
        exp.add_figure("val/curves", fig, global_step=self.current_epoch)

    # ------------------------------------------------------------------ checkpoint
    def on_load_checkpoint(self, checkpoint: dict) -> None:
        check_checkpoint(checkpoint, "checkpoint", kind=self.kind,
                         task=None if self.task_info is None else self.task_info.task)
        meta = checkpoint["tdcr"]
        # closed-form buffers (e.g. the kernel centres) have data-dependent shapes: rebuild first
        self.model = build_model(meta["kind"], **meta["model_hparams"]).to(self.device)
        checkpoint["state_dict"].pop("_anchor", None)  # checkpoints written before the anchor was removed

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["tdcr"] = {"format": CHECKPOINT_FORMAT, "kind": self.kind, "model_hparams": self.model.hparams(),
                              "task_info": None if self.task_info is None else self.task_info.to_dict()}
