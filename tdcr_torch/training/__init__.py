"""Training: one LightningDataModule and one LightningModule for all models, and the CLI."""

from .data import DemoDataModule
from .module import TrajectoryLearner

__all__ = ["DemoDataModule", "TrajectoryLearner"]
