"""Parsing task configs (``configs/tasks/*.yaml``): field parsers that name the field and the
file in every error, and the keys every task shares. Each task class declares its own keys
(:attr:`~tdcr_torch.tasks.base.Task.CONFIG_FIELDS`) and builds itself in
:meth:`~tdcr_torch.tasks.base.Task.from_config`."""

from __future__ import annotations

import math
from typing import Mapping

from .geometry import Plane

__all__ = ["ConfigError", "fail", "number", "vector", "vec3", "value_range", "sizes", "plane", "mesh_file", "COMMON_KEYS"]

COMMON_KEYS = {"task", "robot", "protocol", "demonstrator"}


class ConfigError(ValueError):
    """A task config error: ``"<file>: field '<name>': <what>"``."""


def fail(src, fld, msg) -> ConfigError:
    return ConfigError(f"{src}: field '{fld}': {msg}")


def number(v, src, fld):
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            raise fail(src, fld, f"expected a number, got {v!r}") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise fail(src, fld, f"expected a finite number, got {v!r}")
    return float(v)


def vector(v, n, src, fld):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise fail(src, fld, f"expected a list of {n} numbers, got {v!r}")
    return tuple(number(x, src, f"{fld}[{i}]") for i, x in enumerate(v))


def value_range(v, src, fld, positive=True):
    lo, hi = vector(v, 2, src, fld)
    if not lo <= hi or (positive and lo <= 0):
        raise fail(src, fld, f"expected 0 < low <= high, got {v!r}")
    return lo, hi


def sizes(v, src, fld):
    a = vector(v, 2, src, fld)
    if min(a) <= 0:
        raise fail(src, fld, f"expected two positive sizes (m), got {v!r}")
    return a


def plane(v, src, fld):
    if not isinstance(v, Mapping) or set(v) != {"origin", "width", "height"}:
        raise fail(src, fld, "expected {origin: [x, y, z], width: [..], height: [..]}")
    o, w, h = (vector(v[k], 3, src, f"{fld}.{k}") for k in ("origin", "width", "height"))
    if math.hypot(*w) == 0 or math.hypot(*h) == 0:
        raise fail(src, fld, "width and height axes must be non-zero")
    return Plane(o, w, h)


def vec3(v, src, fld):
    return vector(v, 3, src, fld)


def mesh_file(path, scale: float, transform, base_dir=None):
    """A mesh named in a config: ``path`` (relative to the config's folder ``base_dir`` when not
    found as given), ``scale`` its units in m and ``transform`` its frame
    (:func:`~.geometry.parse_transform`). The loader's ``ValueError`` passes through."""
    from pathlib import Path

    from .geometry import TriangleMesh

    mp = Path(str(path))
    if not mp.is_absolute() and base_dir is not None and not mp.exists():
        mp = base_dir / mp
    return TriangleMesh.from_file(mp, scale=scale, transform=transform)
