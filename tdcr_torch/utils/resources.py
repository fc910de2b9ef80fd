"""Files shipped inside the package (robots, task and model configs), found through
``importlib.resources`` so they load the same from a checkout, an editable install or a wheel.

    >>> shipped("robots", "paper_plane.yaml")            # .../tdcr_torch/configs/robots/paper_plane.yaml
    >>> shipped_config("eight/mlp")                      # .../tdcr_torch/configs/eight/mlp.yaml
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["config_root", "shipped", "shipped_config"]


def config_root() -> Path:
    """The folder of shipped configs (``tdcr_torch/configs``; the repository's ``configs`` links here)."""
    return Path(str(files("tdcr_torch") / "configs"))


def shipped(*parts: str) -> Path | None:
    """A shipped config file, or ``None`` when there is none of that name."""
    p = config_root().joinpath(*parts)
    return p if p.is_file() else None


def shipped_config(name: str) -> Path | None:
    """A model config by its shipped name ``<task>/<model>`` (``.yaml`` optional), or ``None``."""
    n = name[: -len(".yaml")] if name.endswith(".yaml") else name
    n = n[len("configs/"):] if n.startswith("configs/") else n
    parts = n.split("/")
    if len(parts) != 2 or not all(parts):
        return None
    return shipped(parts[0], parts[1] + ".yaml")
