"""Checkpoints of a fit: ``best.ckpt`` (lowest ``val/frechet``) and ``last.ckpt`` (the last epoch).

Lightning's ``ModelCheckpoint(save_last=True)`` writes ``last.ckpt`` only when it also writes a
top-k checkpoint (so after 30 epochs it may hold epoch 16, the best), and it saves only after an
optimizer step (closed-form models take none). This callback does neither: ``last.ckpt`` is
rewritten at the end of every training epoch, so ``--ckpt_path .../last.ckpt`` resumes where
training stopped; ``best.ckpt`` whenever the monitored metric improves. Files go to
``<run folder>/checkpoints/`` and are written through Lightning's checkpoint IO, which writes to a
temporary file and moves it into place (a killed process leaves the previous file).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

__all__ = ["TdcrCheckpoint"]


class TdcrCheckpoint(Callback):
    """Args:
        monitor: metric to select ``best.ckpt`` on (minimized).
        dirpath: folder (default: ``<trainer.log_dir>/checkpoints``).
    """

    def __init__(self, monitor: str = "val/frechet", dirpath: str | None = None):
        self.monitor = monitor
        self.dirpath = dirpath
        self.best_model_score: float | None = None
        self.best_model_path = ""
        self.best_epoch: int | None = None
        self.last_model_path = ""

    def _dir(self, trainer: "pl.Trainer") -> Path:
        if self.dirpath is None:
            self.dirpath = str(Path(trainer.log_dir or trainer.default_root_dir) / "checkpoints")
        return Path(self.dirpath)

    @staticmethod
    def _fitting(trainer: "pl.Trainer") -> bool:
        from lightning.pytorch.trainer.states import TrainerFn

        return trainer.state.fn == TrainerFn.FITTING and not trainer.sanity_checking and not trainer.fast_dev_run

    def on_validation_end(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        if not self._fitting(trainer):
            return
        v = trainer.callback_metrics.get(self.monitor)
        if v is None:
            return
        v = float(v)
        if math.isfinite(v) and (self.best_model_score is None or v < self.best_model_score):
            self.best_model_score, self.best_epoch = v, trainer.current_epoch
            path = self._dir(trainer) / "best.ckpt"
            self.best_model_path = str(path)
            trainer.save_checkpoint(path)

    def on_train_epoch_end(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        if not self._fitting(trainer):
            return
        path = self._dir(trainer) / "last.ckpt"
        self.last_model_path = str(path)
        trainer.save_checkpoint(path)

    def state_dict(self) -> dict[str, Any]:
        return {"monitor": self.monitor, "best_model_score": self.best_model_score,
                "best_model_path": self.best_model_path, "best_epoch": self.best_epoch,
                "last_model_path": self.last_model_path, "dirpath": self.dirpath}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("monitor") == self.monitor:
            self.best_model_score = state_dict.get("best_model_score")
            self.best_model_path = state_dict.get("best_model_path", "")
            self.best_epoch = state_dict.get("best_epoch")
        # a resumed fit writes its checkpoints into its own run folder (the logger's new version)
