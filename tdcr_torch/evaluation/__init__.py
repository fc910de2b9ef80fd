"""Evaluation: curve distances (discrete Fréchet) and, later, the paper's experiments."""

from .frechet import frechet

__all__ = ["frechet"]
