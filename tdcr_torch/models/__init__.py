"""Context -> trajectory models behind one interface (see :mod:`.base`)."""

from .base import TrajectoryModel
from .kernel_ridge import RBFKernelRidge
from .mlp import TrajectoryNetwork
from .ridge import LinearRidge

MODELS = {cls.kind: cls for cls in (LinearRidge, RBFKernelRidge, TrajectoryNetwork)}


def build_model(kind: str, **hparams) -> TrajectoryModel:
    """A model from its registry name and plain-type hyperparameters (as saved in checkpoints)."""
    if kind not in MODELS:
        raise ValueError(f"model: expected one of {sorted(MODELS)}, got {kind!r}")
    return MODELS[kind](**hparams)


def model_kind(model: TrajectoryModel) -> str:
    """The registry name of a model (its class's ``kind``)."""
    if MODELS.get(getattr(model, "kind", None)) is not type(model):
        raise ValueError(f"unknown model type {type(model).__name__}")
    return model.kind


__all__ = ["TrajectoryModel", "LinearRidge", "RBFKernelRidge", "TrajectoryNetwork", "MODELS", "build_model",
           "model_kind"]
