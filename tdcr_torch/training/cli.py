"""``tdcr fit|validate|test|predict --config configs/<task>/<model>.yaml`` (LightningCLI).

Defaults added here (overridable in YAML or on the command line): a TensorBoard logger under
``runs/`` without the placeholder ``hp_metric``, a ``ModelCheckpoint`` on ``val/frechet`` (plus
``last.ckpt``), the seed ``0`` (recorded in the saved ``config.yaml``), and a writer that stores
``predict`` results as ``predictions.json`` in the run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.cli import LightningCLI

from ..utils.io import write_text_atomic
from .data import DemoDataModule
from .module import TrajectoryLearner

__all__ = ["TdcrCLI", "lightning_main", "PredictionsJSON"]


class PredictionsJSON(BasePredictionWriter):
    """Writes predicted waypoints of ``tdcr predict`` to ``<run>/predictions.json`` (m)."""

    def __init__(self):
        super().__init__(write_interval="epoch")

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices):
        import torch

        preds = torch.cat([p.detach().double().cpu() for p in predictions]) if predictions else torch.zeros(0)
        out = Path(trainer.log_dir or ".") / "predictions.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out, json.dumps({"units": "m", "shape": list(preds.shape), "waypoints": preds.tolist()}))
        print(f"predictions written to {out}")


class TdcrCLI(LightningCLI):
    def add_arguments_to_parser(self, parser):
        parser.link_arguments("data.context_dim", "model.context_dim", apply_on="instantiate")
        parser.link_arguments("data.M", "model.n_waypoints", apply_on="instantiate")
        parser.link_arguments("data.task_info", "model.task_info", apply_on="instantiate")


def _trainer_defaults() -> dict:
    from lightning.pytorch.callbacks import ModelCheckpoint

    return {
        "logger": {"class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                   "init_args": {"save_dir": "runs", "name": "tdcr", "default_hp_metric": False}},
        "callbacks": [ModelCheckpoint(monitor="val/frechet", mode="min", save_last=True, filename="best-{epoch}"),
                      PredictionsJSON()],
        "log_every_n_steps": 1,
        "enable_model_summary": False,
        "accelerator": "cpu",
        "deterministic": True,
        "inference_mode": False,  # executed-curve evaluation runs IK, which needs autograd
    }


def lightning_main(args: list[str]) -> int:
    TdcrCLI(TrajectoryLearner, DemoDataModule, args=args, seed_everything_default=0,
            save_config_kwargs={"overwrite": True}, trainer_defaults=_trainer_defaults(),
            parser_kwargs={"prog": f"tdcr {args[0] if args else ''}".strip()})
    return 0
