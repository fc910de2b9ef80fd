"""Evaluation: curve distances (discrete Fréchet), the paper's metrics computed the authors' way
(:mod:`.metrics`) and the figures (:mod:`.plots`)."""

from .frechet import frechet

__all__ = ["frechet"]
