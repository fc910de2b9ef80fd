"""Context -> trajectory models behind one interface (see :mod:`.base`)."""

from .base import TrajectoryModel
from .kernel_ridge import RBFKernelRidge
from .mlp import TrajectoryNetwork
from .ridge import LinearRidge

MODELS = {"ridge": LinearRidge, "kernel_ridge": RBFKernelRidge, "mlp": TrajectoryNetwork}


def build_model(kind: str, **hparams) -> TrajectoryModel:
    """A model from its registry name and plain-type hyperparameters (as saved in checkpoints)."""
    if kind not in MODELS:
        raise ValueError(f"model: expected one of {sorted(MODELS)}, got {kind!r}")
    return MODELS[kind](**hparams)


def model_kind(model: TrajectoryModel) -> str:
    for k, cls in MODELS.items():
        if type(model) is cls:
            return k
    raise ValueError(f"unknown model type {type(model).__name__}")


__all__ = ["TrajectoryModel", "LinearRidge", "RBFKernelRidge", "TrajectoryNetwork", "MODELS", "build_model",
           "model_kind"]
