"""Tasks: context, context sampler, environment and ideal curve (see :mod:`.base`).

    >>> from tdcr_torch.tasks import load_task
    >>> task = load_task("eight")                 # configs/tasks/eight.yaml
    >>> kappa = task.sample_contexts(4, torch.Generator().manual_seed(0))   # (4, 6)
    >>> curve = task.ideal_curve(kappa[0])         # (400, 3), metres, robot base frame
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import yaml

from .ablation import AblationTask
from .base import ContextField, Protocol, Task, polyline_length, resample_polyline
from .double_sphere import DoubleSphereTask
from .eight import EightTask
from .config import fail
from .geometry import Plane, Sphere, SphereUnion, Surface, TriangleMesh, parse_transform
from .pleural import PleuralTask

__all__ = ["Task", "ContextField", "Protocol", "EightTask", "DoubleSphereTask", "PleuralTask", "AblationTask", "TASKS",
           "load_task", "task_from_dict", "Plane", "Sphere", "SphereUnion", "Surface", "TriangleMesh",
           "resample_polyline", "polyline_length", "parse_transform"]

TASKS = {"eight": EightTask, "double_sphere": DoubleSphereTask, "pleural": PleuralTask, "ablation": AblationTask}


def task_from_dict(d: Mapping[str, Any], source: str = "<task config>", base_dir: Path | None = None) -> Task:
    """Build a task from a mapping in the ``configs/tasks`` schema: the class named by ``task``
    (:data:`TASKS`) parses the rest (:meth:`Task.from_config`; errors name field and file)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: expected a mapping")
    name = d.get("task")
    if name not in TASKS:
        raise fail(source, "task", f"expected one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name].from_config(d, source, base_dir)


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
