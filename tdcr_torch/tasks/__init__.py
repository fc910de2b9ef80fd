"""Tasks: context, context sampler, environment and ideal curve (see :mod:`.base`).

    >>> from tdcr_torch.tasks import load_task
    >>> task = load_task("eight")                 # configs/tasks/eight.yaml
    >>> kappa = task.sample_contexts(4, torch.Generator().manual_seed(0))   # (4, 6)
    >>> curve = task.ideal_curve(kappa[0])         # (400, 3), metres, robot base frame
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Mapping

import yaml

from .ablation import AblationTask
from .base import ContextField, Protocol, Task, densify, polyline_length, resample_polyline
from .double_sphere import DoubleSphereTask
from .eight import EightTask
from .config import fail
from .geometry import Plane, Sphere, SphereUnion, Surface, TriangleMesh, parse_transform
from .pleural import PleuralTask
from .scene import SceneTask

__all__ = ["Task", "ContextField", "Protocol", "EightTask", "DoubleSphereTask", "PleuralTask", "AblationTask", "SceneTask", "TASKS",
           "load_task", "task_from_dict", "task_class", "Plane", "Sphere", "SphereUnion", "Surface", "TriangleMesh",
           "resample_polyline", "densify", "polyline_length", "parse_transform"]

TASKS = {"eight": EightTask, "double_sphere": DoubleSphereTask, "pleural": PleuralTask, "ablation": AblationTask,
         "scene": SceneTask}


def task_class(spec: Any, source: str = "<task config>") -> type[Task]:
    """The class a config's ``task`` names: a shipped name (:data:`TASKS`), or a plug-in's
    ``{class_path: my_lab.tasks.Suture, init_args: {...}}`` (a :class:`Task` subclass importable
    from the user's module, as LightningCLI names models). One-line ``ValueError`` naming the
    field for anything else, or when the class cannot be imported."""
    if isinstance(spec, Mapping):
        if "class_path" not in spec or set(spec) - {"class_path", "init_args"}:
            raise fail(source, "task", "expected a shipped name or {class_path: module.Class, init_args: {...}}")
        path = spec["class_path"]
        if not isinstance(path, str) or "." not in path:
            raise fail(source, "task.class_path", f"expected 'package.module.Class', got {path!r}")
        mod, _, name = path.rpartition(".")
        try:
            cls = getattr(importlib.import_module(mod), name)
        except Exception as e:  # noqa: BLE001 - any import failure is the user's module: one line
            msg = str(e).splitlines()[0] if str(e) else ""
            raise fail(source, "task.class_path", f"cannot import {path!r} ({type(e).__name__}: {msg})") from None
        if not (isinstance(cls, type) and issubclass(cls, Task)):
            raise fail(source, "task.class_path", f"{path!r} is not a subclass of tdcr_torch.tasks.Task")
        return cls
    if spec not in TASKS:
        raise fail(source, "task", f"expected one of {sorted(TASKS)} or {{class_path: ...}}, got {spec!r}")
    return TASKS[spec]


def task_from_dict(d: Mapping[str, Any], source: str = "<task config>", base_dir: Path | None = None) -> Task:
    """Build a task from a mapping in the ``configs/tasks`` schema: the class named by ``task``
    (:func:`task_class`: a shipped name, or a plug-in's ``class_path`` whose ``init_args`` join
    the shared keys) parses the rest (:meth:`Task.from_config`; errors name field and file).
    ``task.config`` keeps the mapping as given, so datasets and checkpoints rebuild the same task."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: expected a mapping")
    spec = d.get("task")
    cls = task_class(spec, source)
    if isinstance(spec, Mapping):
        args = spec.get("init_args") or {}
        if not isinstance(args, Mapping):
            raise fail(source, "task.init_args", "expected a mapping")
        rest = {k: v for k, v in d.items() if k != "task"}
        both = set(rest) & set(args)
        if both:
            raise fail(source, f"task.init_args.{sorted(both)[0]}", "also given at the top level")
        task = cls.from_config({**rest, **args}, source, base_dir)
        task.config = dict(d)
        return task
    return cls.from_config(d, source, base_dir)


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
