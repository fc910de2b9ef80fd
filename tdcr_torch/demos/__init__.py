"""Demonstrations: the scripted human-like demonstrator (personas and movement laws in
:mod:`.human`, measures in :mod:`.analysis`), the dataset format. (The reference curves and spreads of a set of demonstrations are metrics:
:mod:`tdcr_torch.evaluation.metrics`.)

    >>> from tdcr_torch.demos import generate, load_dataset
    >>> generate("eight", n=50, seed=0, out="data/eight")      # or protocol=True for train + test
    >>> ds = load_dataset("data/eight"); ds.keyframes(9, "train").shape
    torch.Size([50, 9, 3])
"""

from .dataset import FORMAT, VERSION, DatasetWriter, Demo, DemoDataset, load_dataset
from .demonstrator import DemonstratorConfig, Recording, ScriptedDemonstrator
from .generate import generate
from .human import PERSONAS, Persona

__all__ = ["FORMAT", "VERSION", "DatasetWriter", "Demo", "DemoDataset", "load_dataset", "DemonstratorConfig",
           "Recording", "ScriptedDemonstrator", "generate", "Persona", "PERSONAS"]
