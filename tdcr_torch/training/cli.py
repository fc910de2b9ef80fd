"""``tdcr fit|validate|test|predict --config configs/<task>/<model>.yaml`` (LightningCLI).

The YAML configs are the one place where model hyperparameters and trainer settings live;
``tdcr pipeline``, ``tdcr sweep`` and ``scripts/train_checkpoints.py`` run them through this CLI
(:func:`run_config`). A shipped config may be named without its folder: ``--config eight/mlp``.

Defaults added here (overridable in YAML or on the command line): a TensorBoard logger under
``runs/`` without the placeholder ``hp_metric``; :class:`~.checkpoint.TdcrCheckpoint`
(``best.ckpt`` on ``val/frechet`` and ``last.ckpt`` every epoch, in ``<run>/checkpoints``); the
seed ``0`` (recorded in the saved ``config.yaml``); the accelerator is Lightning's ``auto``.

``validate``/``test``/``predict`` need ``--ckpt_path``; it is checked (readable, a tdcr
checkpoint, the configured model kind, the dataset's task) before anything is created. Their
results go into the fit's run folder (``<run>/test_metrics.json``, ``<run>/predictions.json`` and
TensorBoard events there), or into ``--out DIR``.
"""

from __future__ import annotations

import logging
import sys
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.strategies import DDPStrategy

from ..utils.io import check_output_dir, write_json_atomic
from ..utils.resources import shipped_config
from .checkpoint import TdcrCheckpoint
from .data import DemoDataModule
from ..models.record import check_checkpoint, checkpoint_meta
from .module import TrajectoryLearner

__all__ = ["TdcrCLI", "ClosedFormDDPStrategy", "lightning_main", "run_config", "fit_and_test", "PredictionsJSON", "quiet_lightning"]

SUBCOMMANDS = ("fit", "validate", "test", "predict")


class PredictionsJSON(BasePredictionWriter):
    """Writes ``tdcr predict`` results to ``<run>/predictions.json``: the split, its contexts and the
    predicted waypoints (m)."""

    def __init__(self):
        super().__init__(write_interval="epoch")

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices):
        import torch

        preds = torch.cat([p.detach().double().cpu() for p in predictions]) if predictions else torch.zeros(0)
        dm = trainer.datamodule
        split = dm.predict_split if dm is not None else "?"
        ctx = (dm.test_data if split == "test" else dm.val_data)[0] if dm is not None else torch.zeros(0)
        out = Path(trainer.log_dir or ".") / "predictions.json"
        write_json_atomic(out, {"units": "m", "split": split, "data_dir": getattr(dm, "data_dir", None),
                                "context_names": list(dm.dataset.context_names) if dm is not None else [],
                                "contexts": ctx.tolist(), "shape": list(preds.shape), "waypoints": preds.tolist()})
        print(f"predictions written to {out}", file=sys.stderr)


def quiet_lightning() -> None:
    """No adverts, device banners or deprecation noise from Lightning and jsonargparse (warnings
    about the user's own setup still show)."""
    import os

    os.environ.setdefault("JSONARGPARSE_DEPRECATION_WARNINGS", "off")  # read at each warning
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for pat in ("LightningCLI's args parameter", r".*does not have many workers", r".*treespec.*LeafSpec",
                r".*configure_optimizers` returned `None`", r".*will be overridden by `TdcrCLI",
                r".*sync_dist=True.*", r".*The number of training batches .* is smaller than the logging"):
        warnings.filterwarnings("ignore", message=pat)
    try:
        from jsonargparse import JsonargparseDeprecationWarning

        warnings.filterwarnings("ignore", category=JsonargparseDeprecationWarning)
    except ImportError:  # pragma: no cover - older jsonargparse
        pass


class ClosedFormDDPStrategy(DDPStrategy):
    """DDP for a model solved in closed form (ridge, kernel ridge): the module is left unwrapped,
    as nothing in it takes a gradient (``DistributedDataParallel`` refuses such a module, and
    there is nothing to all-reduce: every process solves the same system on the same full
    training split, :meth:`~tdcr_torch.training.module.TrajectoryLearner.on_fit_start`)."""

    def configure_ddp(self) -> None:
        if any(p.requires_grad for p in self.model.parameters()):
            super().configure_ddp()


def _closed_form_strategy(strategy):
    """The strategy a closed-form model runs under in place of ``strategy`` (a registry name or a
    strategy): :class:`ClosedFormDDPStrategy` with the same settings for a DDP one, else as given."""
    from lightning.pytorch.strategies import StrategyRegistry

    if isinstance(strategy, str) and strategy in StrategyRegistry:
        entry = StrategyRegistry[strategy]
        if issubclass(entry["strategy"], DDPStrategy):
            return ClosedFormDDPStrategy(**entry["init_params"])
    return strategy


class TdcrCLI(LightningCLI):
    """LightningCLI with this project's links, checks and defaults, through its public hooks:
    the checkpoint and output checks after :meth:`parse_arguments` (before any class is
    instantiated or the checkpoint is read), the model's own ``configure_optimizers``
    (``auto_configure_optimizers=False``), results beside the fit's run folder and closed-form
    models under :class:`ClosedFormDDPStrategy` (:meth:`instantiate_trainer`)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("auto_configure_optimizers", False)  # TrajectoryLearner.configure_optimizers (lr, weight_decay)
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser):
        parser.link_arguments("data.context_dim", "model.context_dim", apply_on="instantiate")
        parser.link_arguments("data.M", "model.n_waypoints", apply_on="instantiate")
        parser.link_arguments("data.task_info", "model.task_info", apply_on="instantiate")
        parser.add_argument("--out", type=str | None, default=None,
                            help="validate/test/predict: folder for the results (default: the fit's run folder)")

    def parse_arguments(self, parser, args) -> None:
        """Parse, then check the checkpoint and the output folder (one line naming the argument)."""
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        cfg = self.config[sub] if sub else None
        if cfg is None:
            return
        ckpt = cfg.get("ckpt_path")
        if sub == "fit" and cfg.get("out") is not None:
            raise ValueError("--out: only for validate/test/predict (fit writes to trainer.logger's save_dir)")
        if sub != "fit" and not ckpt:
            raise ValueError(f"{sub}: needs --ckpt_path (a checkpoint written by `tdcr fit`, e.g. "
                             f"runs/<name>/version_0/checkpoints/best.ckpt)")
        if ckpt:
            self._ckpt = checkpoint_meta(ckpt)
            if cfg.get("out") is not None:
                check_output_dir(cfg.get("out"), "--out")

    def before_instantiate_classes(self) -> None:
        sub = self.config.subcommand
        cfg = self.config[sub]
        ckpt = cfg.get("ckpt_path")
        if ckpt:  # the checkpoint read in parse_arguments must fit the configured model and data
            from .. import models

            model_cp = str(cfg.model.model.class_path) if cfg.get("model") and cfg.model.get("model") else ""
            kind = getattr(getattr(models, model_cp.rsplit(".", 1)[-1], None), "kind", None)
            data_dir = cfg.data.get("data_dir") if cfg.get("data") else None
            task = None
            if data_dir and Path(data_dir).is_dir():
                from ..demos.dataset import load_dataset

                task = load_dataset(data_dir).task_name
            check_checkpoint(self._ckpt, str(ckpt), kind=kind, task=task)
        if sub == "fit":
            save = cfg.trainer.get("logger")
            if save and hasattr(save, "init_args") and save.init_args.get("save_dir"):
                check_output_dir(save.init_args.save_dir, "trainer.logger.init_args.save_dir")

    def instantiate_trainer(self, **kwargs: Any):
        sub = self.subcommand
        if getattr(self.model, "closed_form", False):
            init = self.config_init.get(sub, self.config_init) if sub else self.config_init
            trainer_cfg = init.get("trainer") or {}
            kwargs["strategy"] = _closed_form_strategy(trainer_cfg.get("strategy", "auto"))
        if sub != "fit":
            # results go beside the fit's own config.yaml: never overwrite it
            self.save_config_kwargs = {**self.save_config_kwargs, "config_filename": f"{sub}_config.yaml"}
            from lightning.pytorch.loggers import TensorBoardLogger

            cfg = self.config[sub]
            out = cfg.get("out")
            if out is None:  # the fit's run folder: <save_dir>/<name>/<version>/checkpoints/x.ckpt
                ck = Path(cfg.ckpt_path).resolve()
                run = ck.parent.parent if ck.parent.name == "checkpoints" else ck.parent
            else:
                run = Path(out).resolve()
            kwargs["logger"] = TensorBoardLogger(save_dir=str(run.parent), name="", version=run.name,
                                                 default_hp_metric=False)
        return super().instantiate_trainer(**kwargs)

    def after_validate(self) -> None:
        self._write_metrics("validate")

    def after_test(self) -> None:
        self._write_metrics("test")

    def _write_metrics(self, sub: str) -> None:
        t = self.trainer
        if not t.is_global_zero:
            return
        out = Path(t.log_dir) / f"{sub}_metrics.json"
        cfg = self.config[sub]
        write_json_atomic(out, {"ckpt_path": str(cfg.ckpt_path), "data_dir": str(cfg.data.data_dir),
                                "split": "test" if sub == "test" else "val", "units": "m",
                                "metrics": {k: float(v) for k, v in t.callback_metrics.items()}})
        print(f"{sub} metrics written to {out}", file=sys.stderr)


def _trainer_defaults() -> dict:
    return {
        "logger": {"class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                   "init_args": {"save_dir": "runs", "name": "tdcr", "default_hp_metric": False}},
        "callbacks": [TdcrCheckpoint(), PredictionsJSON()],
        "enable_checkpointing": False,  # TdcrCheckpoint writes best.ckpt / last.ckpt
        "log_every_n_steps": 1,
        "enable_model_summary": False,
        "deterministic": True,
        "inference_mode": False,  # executed-curve evaluation runs IK, which may need autograd
    }


def _resolve_configs(args: list[str]) -> list[str]:
    """``--config eight/mlp`` (or ``configs/eight/mlp.yaml`` from another folder) -> the shipped file."""
    out = list(args)
    for i, a in enumerate(out):
        val, pre = (out[i + 1], None) if a == "--config" and i + 1 < len(out) else \
            (a.split("=", 1)[1], "--config=") if a.startswith("--config=") else (None, None)
        if val is None or Path(val).exists():
            continue
        found = shipped_config(val)
        if found is not None:
            if pre:
                out[i] = pre + str(found)
            else:
                out[i + 1] = str(found)
    return out


def _cli(args: list[str], run: bool = True) -> TdcrCLI:
    from jsonargparse import ArgumentError

    quiet_lightning()
    try:
        return TdcrCLI(TrajectoryLearner, DemoDataModule, args=_resolve_configs(args), seed_everything_default=0,
                       save_config_kwargs={"overwrite": True}, trainer_defaults=_trainer_defaults(), run=run,
                       parser_kwargs={"prog": f"tdcr {args[0] if args else ''}".strip(), "exit_on_error": False, "allow_abbrev": False})
    except ArgumentError as e:  # a typo'd key, a bad value: one line, not a usage dump
        msg = " ".join(str(e).split())
        raise ValueError(f"{msg[:400]} (see `tdcr {args[0] if args else 'fit'} --help`)") from None


def lightning_main(args: list[str]) -> int:
    if not args or args[0] not in SUBCOMMANDS:
        raise ValueError(f"expected one of {', '.join(SUBCOMMANDS)}")
    _cli(args)
    return 0


def run_config(config: str | Path, overrides: list[str] = (), subcommand: str = "fit") -> TdcrCLI:
    """Run a config through the CLI from Python (what ``tdcr fit --config CONFIG ...`` does) and
    return the CLI object (``.trainer``, ``.model``, ``.datamodule``). ``overrides`` are CLI
    arguments such as ``["--data.data_dir", "data/eight", "--trainer.max_epochs", "10"]``."""
    return _cli([subcommand, "--config", str(config), *overrides])


def fit_and_test(config: str | Path, data_dir: str | Path, runs: str | Path, name: str, *, seed: int = 0,
                 test: bool = True, overrides: list[str] = (), progress: bool = False):
    """Fit one model from its config (the shared Lightning loop) and, unless ``test=False``, test
    the best checkpoint on the dataset's test split. Returns ``(best checkpoint, metrics)`` with
    ``val/best_frechet`` always and the ``test/...`` metrics when tested (m)."""
    args = ["--data.data_dir", str(data_dir), "--trainer.logger.init_args.save_dir", str(runs),
            "--trainer.logger.init_args.name", name, "--trainer.enable_progress_bar", str(progress).lower(),
            "--seed_everything", str(seed), *overrides]
    cli = run_config(config, args)
    ck = next(c for c in cli.trainer.callbacks if isinstance(c, TdcrCheckpoint))
    best = ck.best_model_path or ck.last_model_path
    out = {"val/best_frechet": float("nan") if ck.best_model_score is None else float(ck.best_model_score)}
    if test:
        res = cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=best, verbose=False)[0]
        out.update({k: float(v) for k, v in res.items()})
    return Path(best), out
