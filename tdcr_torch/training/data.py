"""The LightningDataModule shared by all models: demonstrations -> (context, keyframes) pairs.

Splits: ``val_fraction`` of the dataset's *training* demonstrations (a seeded permutation) is the
validation split used for selection; the dataset's ``test`` demonstrations are only used by
``tdcr test``. Keyframes: each demonstration's tip path resampled to ``M`` waypoints by arc length
(default: the task protocol's M, the paper's 9 for the eight and the anatomy, 5 for the spheres).

Batches are ``(κ (B, k), keyframes (B, M, 3), keyframe configurations (B, M, n_q), index (B,))``:
the recorded configurations sampled where the keyframes are (``Demo.keyframe_q``; the
configuration-space loss compares with them) and each demonstration's position in its split
(the training loss keeps its IK warm starts by it). ``train_data``/``val_data``/``test_data`` stay
the ``(κ, keyframes)`` pairs; ``train_q``/``val_q``/``test_q`` hold the configurations.
"""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, TensorDataset

from ..demos.dataset import load_dataset
from ..models.record import TaskInfo

__all__ = ["DemoDataModule"]


class DemoDataModule(pl.LightningDataModule):
    """Args:
        data_dir: a ``tdcr-demos`` dataset folder.
        keyframes: waypoints M (default: the task protocol's).
        val_fraction: share of the training demonstrations held out for validation.
        seed: seed of the train/validation permutation.
        batch_size: ``0`` = the whole split in one batch (the datasets are small).
    """

    def __init__(self, data_dir: str = "data/eight", keyframes: int | None = None, val_fraction: float = 0.2,
                 seed: int = 0, batch_size: int = 0):
        super().__init__()
        if not 0 <= val_fraction < 1:
            raise ValueError(f"val_fraction: must be in [0, 1), got {val_fraction}")
        self.data_dir = data_dir
        self.keyframes = keyframes
        self.val_fraction = val_fraction
        self.seed = seed
        self.batch_size = batch_size
        self._loaded = False
        self.prepare()  # small datasets: load now so the CLI can link context_dim / n_waypoints

    def prepare(self) -> None:
        """Load the dataset and build the splits (idempotent; also usable without a Trainer)."""
        if self._loaded:
            return
        if not Path(self.data_dir).exists():
            raise ValueError(f"data_dir: {self.data_dir} does not exist (make it with `tdcr demos generate`)")
        ds = load_dataset(self.data_dir)
        self.dataset = ds
        self.task_config = ds.header["task"].get("config") or {"task": ds.task_name}
        M = self.keyframes or int(ds.header["task"]["protocol"]["keyframes"])
        self.M = M
        train = ds.split("train")
        if len(train) < 2:
            raise ValueError(f"{self.data_dir}: needs at least 2 training demonstrations, has {len(train)}")
        g = torch.Generator().manual_seed(self.seed)
        perm = torch.randperm(len(train), generator=g).tolist()
        n_val = int(round(self.val_fraction * len(train)))
        n_val = min(max(n_val, 1 if self.val_fraction > 0 else 0), len(train) - 1)
        val_idx, tr_idx = perm[:n_val], perm[n_val:]

        rotation = bool(ds.robot_spec().rotation)
        n_q = int(ds.header["n_q"])

        def pack(demos):
            if not demos:
                return (torch.zeros(0, len(ds.context_names), dtype=torch.float64),
                        torch.zeros(0, M, 3, dtype=torch.float64)), torch.zeros(0, M, n_q, dtype=torch.float64)
            return ((torch.stack([d.context for d in demos]), torch.stack([d.keyframes(M) for d in demos])),
                    torch.stack([d.keyframe_q(M, rotation) for d in demos]))

        self.train_demos = [train[i] for i in tr_idx]
        self.val_demos = [train[i] for i in val_idx]
        self.test_demos = ds.split("test")
        self.train_data, self.train_q = pack(self.train_demos)
        self.val_data, self.val_q = pack(self.val_demos)
        self.test_data, self.test_q = pack(self.test_demos)
        self.context_dim = self.train_data[0].shape[1]
        X = self.train_data[0]
        self.task_info = TaskInfo(task=ds.task_name, task_config=self.task_config, robot=ds.header["robot"],
                                  context_names=list(ds.context_names), keyframes=M, data_dir=str(self.data_dir),
                                  context_min=X.min(0).values.tolist(), context_max=X.max(0).values.tolist(),
                                  n_train=len(self.train_demos), n_val=len(self.val_demos))
        self._loaded = True

    def setup(self, stage: str | None = None) -> None:
        self.prepare()

    def _loader(self, data, q, shuffle=False):
        n = len(data[0])
        bs = n if self.batch_size in (0, None) else min(self.batch_size, max(n, 1))
        g = torch.Generator().manual_seed(self.seed)
        return DataLoader(TensorDataset(*data, q, torch.arange(n)), batch_size=max(bs, 1), shuffle=shuffle,
                          generator=g)

    def train_dataloader(self):
        return self._loader(self.train_data, self.train_q, shuffle=self.batch_size not in (0, None))

    def val_dataloader(self):
        return self._loader(self.val_data, self.val_q)

    def test_dataloader(self):
        if len(self.test_data[0]) == 0:
            raise ValueError(f"{self.data_dir}: has no test demonstrations (generate with --split test or --protocol)")
        return self._loader(self.test_data, self.test_q)

    @property
    def predict_split(self) -> str:
        """The split ``tdcr predict`` runs on: ``test`` when the dataset has one, else ``val``."""
        return "test" if len(self.test_data[0]) else "val"

    def predict_dataloader(self):
        test = self.predict_split == "test"
        return self._loader(self.test_data if test else self.val_data, self.test_q if test else self.val_q)
