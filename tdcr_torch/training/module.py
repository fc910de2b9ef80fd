"""One LightningModule for all three models.

* **Closed-form models** (ridge, kernel ridge) are solved in ``on_fit_start``, i.e. before the
  sanity-check validation and before any training step, so every validation (including the one
  Lightning runs before ``on_train_epoch_end``) sees the solved model. Each training step then
  only logs the training loss and calls an optimizer step on an empty "anchor" parameter: that
  keeps one code path for all models, gives a model with no parameters a valid optimizer (an
  ``optimizer:`` block in YAML cannot break it) and counts as a step, so ``ModelCheckpoint`` —
  which saves only after an optimizer step — writes a checkpoint. One epoch suffices.
* **The trajectory network** trains with Adam on the MSE of the paper's eq. 4 (manual
  optimization, the same loop).

Logged (TensorBoard, headless): ``train/loss``, ``val/loss``, ``val/frechet`` (predicted waypoints
vs. demonstrated keyframes, discrete Fréchet, m), every ``executed_every_n_epochs`` (and at test)
``val/executed_frechet``: the waypoints executed on the robot by warm-started trajectory IK;
hyperparameters together with the final metrics (no ``hp_metric`` placeholder); a figure of
predicted vs. demonstrated curves.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor, nn

from ..evaluation.frechet import frechet
from ..models import build_model, model_kind

__all__ = ["TrajectoryLearner"]


class TrajectoryLearner(pl.LightningModule):
    """Args:
        kind: ``ridge`` | ``kernel_ridge`` | ``mlp``.
        context_dim, n_waypoints: set from the data module (linked by the CLI).
        alpha, gamma, n_centers: ridge / kernel ridge hyperparameters.
        depth, width: trajectory-network architecture.
        standardize: z-score contexts and waypoints inside the model.
        lr, weight_decay: Adam settings (network only).
        executed_every_n_epochs: evaluate executed curves (IK on the robot) every N epochs
            (0: only in the last epoch of fitting; always at test).
        validate_executed: ``False`` skips executed curves during fitting altogether (sweeps).
        task_info: task/robot description from the data module (saved in the checkpoint).
    """

    def __init__(self, kind: str = "mlp", context_dim: int = 6, n_waypoints: int = 9, alpha: float = 0.1,
                 gamma: float = 10.0, n_centers: int | None = None, depth: int = 2, width: int = 128,
                 standardize: bool = False, lr: float = 1e-3, weight_decay: float = 0.0,
                 executed_every_n_epochs: int = 0, validate_executed: bool = True, task_info: dict | None = None):
        super().__init__()
        self.save_hyperparameters()
        self.automatic_optimization = False
        hp: dict[str, Any] = dict(context_dim=context_dim, n_waypoints=n_waypoints, standardize=standardize)
        if kind == "ridge":
            hp.update(alpha=alpha)
        elif kind == "kernel_ridge":
            hp.update(alpha=alpha, gamma=gamma, n_centers=n_centers)
        elif kind == "mlp":
            hp.update(depth=depth, width=width)
        self.model = build_model(kind, **hp)
        self._anchor = nn.Parameter(torch.zeros(0))
        self._robot = None
        self._best_val = float("inf")

    # ------------------------------------------------------------------ helpers
    @property
    def closed_form(self) -> bool:
        return self.model.closed_form

    def forward(self, kappa: Tensor) -> Tensor:
        return self.model(kappa)

    def _loss(self, pred: Tensor, target: Tensor) -> Tensor:
        return ((pred - target.to(pred)) ** 2).mean()  # eq. 4: mean over waypoints and coordinates

    def robot(self):
        if self._robot is None:
            from ..robot import TendonRobot, robot_from_dict

            info = self.hparams.task_info or {}
            if "robot" not in info:
                raise ValueError("task_info: no robot recorded; cannot execute curves")
            self._robot = TendonRobot(robot_from_dict(info["robot"], "checkpoint"))
        return self._robot

    def execute(self, waypoints: Tensor) -> Tensor:
        """Executed tip positions ``(B, M, 3)``: bounded IK along the waypoints, warm-started."""
        from ..planning.plan import execute_waypoints

        return execute_waypoints(self.robot(), waypoints.cpu())[1]

    # ------------------------------------------------------------------ fit
    def on_fit_start(self) -> None:
        dm = self.trainer.datamodule
        X, T = dm.train_data
        if self.closed_form:
            self.model.fit(X, T)
        else:
            self.model.set_scaling(X, T)

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        return torch.optim.Adam(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    def training_step(self, batch, batch_idx):
        X, T = batch
        opt = self.optimizers()
        opt.zero_grad()
        if self.closed_form:
            with torch.no_grad():
                loss = self._loss(self.model(X), T)
        else:
            loss = self._loss(self.model(X), T)
            self.manual_backward(loss)
        opt.step()
        self.log("train/loss", loss.float(), prog_bar=True, on_epoch=True, on_step=False, batch_size=len(X))
        return loss

    def _eval(self, batch, prefix: str, executed: bool):
        X, T = batch
        pred = self.model(X)
        n = len(X)
        self.log(f"{prefix}/loss", self._loss(pred, T).float(), prog_bar=True, batch_size=n)
        fr = frechet(pred.double(), T.double()).mean()
        self.log(f"{prefix}/frechet", fr.float(), prog_bar=True, batch_size=n)
        if executed:
            ex = self.execute(pred)
            self.log(f"{prefix}/executed_frechet", frechet(ex, T.double().cpu()).mean().float(), batch_size=n)
            self.log(f"{prefix}/ik_error", (ex - pred.double().cpu()).norm(dim=-1).max().float(), batch_size=n)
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
        hp = {k: v for k, v in self.hparams.items() if k != "task_info" and v is not None}
        hp["task"] = (self.hparams.task_info or {}).get("task", "?")
        try:
            logger.log_hyperparams(hp, metrics)
        except TypeError:  # loggers without a metrics argument
            logger.log_hyperparams(hp)

    def _log_figure(self, X, pred, T) -> None:
        exp = getattr(self.logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_figure"):
            return
        from ..apps.plots import curves_figure

        fig = curves_figure(pred[:3].detach().double().cpu(), T[:3].double().cpu(),
                            title=f"{self.hparams.kind}: predicted vs demonstrated (epoch {self.current_epoch})")
        exp.add_figure("val/curves", fig, global_step=self.global_step)

    # ------------------------------------------------------------------ checkpoint
    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # closed-form buffers (e.g. the kernel centres) have data-dependent shapes: rebuild first
        meta = checkpoint.get("tdcr")
        if meta:
            self.model = build_model(meta["kind"], **meta["model_hparams"])

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["tdcr"] = {"format": 1, "kind": model_kind(self.model), "model_hparams": self.model.hparams(),
                              "task_info": self.hparams.task_info}
