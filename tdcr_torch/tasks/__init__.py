"""Tasks: context, context sampler, environment and ideal curve (see :mod:`.base`).

    >>> from tdcr_torch.tasks import load_task
    >>> task = load_task("eight")                 # configs/tasks/eight.yaml
    >>> kappa = task.sample_contexts(4, torch.Generator().manual_seed(0))   # (4, 6)
    >>> curve = task.ideal_curve(kappa[0])         # (400, 3), metres, robot base frame
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import yaml

from .base import ContextField, Protocol, Task, polyline_length, resample_polyline
from .double_sphere import DoubleSphereTask
from .eight import EightTask
from .geometry import Plane, Sphere, SphereUnion, Surface, TriangleMesh, parse_transform
from .pleural import PleuralTask

__all__ = ["Task", "ContextField", "Protocol", "EightTask", "DoubleSphereTask", "PleuralTask", "TASKS",
           "load_task", "task_from_dict", "Plane", "Sphere", "SphereUnion", "Surface", "TriangleMesh",
           "resample_polyline", "polyline_length", "parse_transform"]

TASKS = {"eight": EightTask, "double_sphere": DoubleSphereTask, "pleural": PleuralTask}


def _fail(src, fld, msg):
    return ValueError(f"{src}: field '{fld}': {msg}")


def _num(v, src, fld):
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            raise _fail(src, fld, f"expected a number, got {v!r}") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(src, fld, f"expected a finite number, got {v!r}")
    return float(v)


def _vec(v, n, src, fld):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise _fail(src, fld, f"expected a list of {n} numbers, got {v!r}")
    return tuple(_num(x, src, f"{fld}[{i}]") for i, x in enumerate(v))


def _range(v, src, fld, positive=True):
    lo, hi = _vec(v, 2, src, fld)
    if not lo <= hi or (positive and lo <= 0):
        raise _fail(src, fld, f"expected 0 < low <= high, got {v!r}")
    return lo, hi


def _sizes(v, src, fld):
    a = _vec(v, 2, src, fld)
    if min(a) <= 0:
        raise _fail(src, fld, f"expected two positive sizes (m), got {v!r}")
    return a


def _plane(v, src, fld):
    if not isinstance(v, Mapping) or set(v) != {"origin", "width", "height"}:
        raise _fail(src, fld, "expected {origin: [x, y, z], width: [..], height: [..]}")
    o, w, h = (_vec(v[k], 3, src, f"{fld}.{k}") for k in ("origin", "width", "height"))
    if math.hypot(*w) == 0 or math.hypot(*h) == 0:
        raise _fail(src, fld, "width and height axes must be non-zero")
    return Plane(o, w, h)


def _vec3(v, src, fld):
    return _vec(v, 3, src, fld)


_COMMON = {"task", "robot", "protocol", "demonstrator"}
# per task: config key -> parser(value, source, field) giving the dataclass argument
_PARSERS = {
    "eight": {"plane": _plane, "p_ref_size": _sizes, "size_range": _range},
    "double_sphere": {"patch": _plane, "patch_size": _sizes, "radius_range": _range, "start_elevation": _num,
                      "sweep_azimuth": _num, "end_elevation": _num, "end_azimuth": _num},
    "pleural": {"start_point": _vec3, "scale_range": _range, "start_noise": _num, "half_diagonals": _sizes},
}
_MESH_KEYS = {"mesh", "mesh_scale", "mesh_transform"}  # pleural only, parsed together
_KEYS = {k: set(v) | (_MESH_KEYS if k == "pleural" else set()) for k, v in _PARSERS.items()}


def task_from_dict(d: Mapping[str, Any], source: str = "<task config>", base_dir: Path | None = None) -> Task:
    """Build a task from a mapping in the ``configs/tasks`` schema (errors name field and file)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: expected a mapping")
    name = d.get("task")
    if name not in TASKS:
        raise _fail(source, "task", f"expected one of {sorted(TASKS)}, got {name!r}")
    unknown = set(d) - _COMMON - _KEYS[name]
    if unknown:
        raise _fail(source, sorted(unknown)[0], f"unknown for task {name!r} (allowed: {sorted(_COMMON | _KEYS[name])})")
    kw: dict[str, Any] = {}
    if "robot" in d:
        if not isinstance(d["robot"], str):
            raise _fail(source, "robot", "expected a robot name or file path")
        kw["robot"] = d["robot"]
    if "protocol" in d:
        p = d["protocol"]
        if not isinstance(p, Mapping) or set(p) - {"n_train", "n_test", "keyframes"}:
            raise _fail(source, "protocol", "expected {n_train, n_test, keyframes}")
        dflt = TASKS[name].__dataclass_fields__["protocol"].default
        vals = {}
        for k in ("n_train", "n_test", "keyframes"):
            v = p.get(k, getattr(dflt, k))
            if isinstance(v, bool) or not isinstance(v, int) or v < (2 if k == "keyframes" else 0):
                raise _fail(source, f"protocol.{k}", f"expected an integer >= {2 if k == 'keyframes' else 0}, got {v!r}")
            vals[k] = v
        kw["protocol"] = Protocol(**vals)
    for k, parse in _PARSERS[name].items():
        if d.get(k) is not None:  # null keeps the default (pleural start_point: chosen automatically)
            kw[k] = parse(d[k], source, k)
    if name == "pleural":
        if d.get("mesh") is not None:
            mp = Path(str(d["mesh"]))
            if not mp.is_absolute() and base_dir is not None and not mp.exists():
                mp = base_dir / mp
            scale = _num(d.get("mesh_scale", 1.0), source, "mesh_scale")
            try:
                kw["mesh"] = TriangleMesh.from_file(mp, scale=scale, transform=d.get("mesh_transform"))
            except ValueError as e:
                raise ValueError(f"{source}: {e}") from None
        elif d.get("mesh_scale") not in (None, 1, 1.0) or d.get("mesh_transform") is not None:
            raise _fail(source, "mesh", "mesh_scale/mesh_transform given without a mesh file")
    task = TASKS[name](**kw)
    task.config = {k: v for k, v in d.items()}
    return task


def load_task(spec: str | Path, **overrides) -> Task:
    """A task from a YAML file, or a shipped name (``eight``, ``double_sphere``, ``pleural``,
    read from ``configs/tasks/NAME.yaml``). ``overrides`` replace top-level config entries
    (e.g. ``mesh=..., mesh_scale=0.001``; ``start_point=None`` lets the pleural task choose)."""
    p = Path(spec)
    if not p.suffix and not p.exists():
        from ..utils.resources import config_root

        p = config_root() / "tasks" / f"{spec}.yaml"
        if not p.exists():
            raise ValueError(f"task: unknown task {str(spec)!r} (shipped: {sorted(TASKS)}) and no such file")
    if not p.exists():
        raise ValueError(f"task: file not found: {p}")
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"{p}: invalid YAML: {e}") from None
    d = dict(d or {})
    d.update(overrides)
    return task_from_dict(d, str(p), base_dir=p.parent)
