"""Robot specification: backbone, tendons and degrees of freedom.

Units are SI throughout (metres, newtons, pascals, radians).

Routing convention (Rucker & Webster 2011; the Utah lab's ``tendon_experiments`` code): tendon ``i``
passes through the cross-section at material arc length ``σ`` at the body-frame point

    r_i(σ) = D_i(σ) · [sin θ_i(σ), cos θ_i(σ), 0]

where ``θ_i`` and ``D_i`` are polynomials in ``σ`` given lowest order first (``C`` and ``D`` in the
lab's TOML files). A straight tendon is ``θ = [θ0]``; a helix is ``θ = [θ0, k]`` (``k`` rad/m, so
``k·L / 2π`` revolutions over the backbone). A tendon terminates at its ``end`` (the material arc
length of its last disk, default the tip ``σ = L``): at ``σ`` only the tendons with ``end > σ`` load
the backbone, so a robot whose tendons end at several places is a multi-segment robot
(:attr:`RobotSpec.segments`).

Configuration ``q = [τ_1 .. τ_N, ℓ, β]``: tensions (N, ``0 ≤ τ_i ≤ max_tension``), then the exposed
(inserted) backbone length ``ℓ`` (m) when insertion is enabled, then the base rotation ``β`` (rad,
about the base z axis) when rotation is enabled. With insertion, only the material
``σ ∈ [L − ℓ, L]`` is outside the base. The lab's *retraction* is ``L − ℓ``.

Two file formats load into :class:`RobotSpec`:

* YAML (``configs/robots/*.yaml``, this project's format, see :func:`load_robot_yaml`);
* the lab's TOML (``[backbone_specs]``, ``[tendon_robot]``, ``[[tendons]]``; other tables such as
  ``[environment]`` or ``[problem]`` are ignored), see :func:`load_robot_toml`.

Any missing, unknown, negative, non-finite or wrongly shaped field raises :class:`ValueError`
naming the field and the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

__all__ = [
    "Backbone",
    "Tendon",
    "RobotSpec",
    "load_robot",
    "load_robot_yaml",
    "load_robot_toml",
    "robot_from_dict",
]


@dataclass(frozen=True)
class Backbone:
    """Elastic backbone (a straight, unloaded reference rod along +z).

    Attributes:
        length: total backbone length ``L`` (m).
        outer_radius, inner_radius: tube radii (m); ``inner_radius = 0`` is a solid rod.
        youngs_modulus: ``E`` (Pa).
        poisson_ratio: ``ν``; the shear modulus is ``G = E / (2(1 + ν))``.
        n_nodes: number ``S ≥ 2`` of backbone nodes (``S − 1`` integration segments over the
            exposed length).
        n_colloc: Chebyshev–Lobatto points at which FK solves the strains (interpolated to the
            integration grid), on each segment of a multi-segment robot; ``0`` (default) solves
            at every one of the ``2S − 1`` grid points. See :mod:`tdcr_torch.robot.collocation` for when collocation pays off.
    """

    length: float
    outer_radius: float
    youngs_modulus: float
    poisson_ratio: float
    n_nodes: int
    inner_radius: float = 0.0
    n_colloc: int = 0

    @property
    def area(self) -> float:
        return math.pi * (self.outer_radius**2 - self.inner_radius**2)

    @property
    def second_moment(self) -> float:
        """Area moment of inertia ``I`` (m^4); the polar moment is ``J = 2I``."""
        return math.pi * (self.outer_radius**4 - self.inner_radius**4) / 4.0

    @property
    def shear_modulus(self) -> float:
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def stiffness_se(self) -> tuple[float, float, float]:
        """Diagonal of ``K_se = diag(GA, GA, EA)`` (N)."""
        ga = self.shear_modulus * self.area
        return (ga, ga, self.youngs_modulus * self.area)

    @property
    def stiffness_bt(self) -> tuple[float, float, float]:
        """Diagonal of ``K_bt = diag(EI, EI, GJ)`` with ``J = 2I`` (N m^2)."""
        ei = self.youngs_modulus * self.second_moment
        return (ei, ei, self.shear_modulus * 2.0 * self.second_moment)


@dataclass(frozen=True)
class Tendon:
    """One tendon, routed at ``D(σ)·[sin θ(σ), cos θ(σ), 0]`` (polynomials lowest order first).

    Attributes:
        theta: coefficients of ``θ(σ)`` (rad, rad/m, rad/m², ...).
        distance: coefficients of ``D(σ)`` (m, m/m, ...); ``D`` must stay positive.
        max_tension: upper tension bound (N); the lower bound is 0.
        min_length, max_length: optional tendon displacement bounds (m) from the lab's files;
            carried for reference, not enforced by FK/IK.
        end: material arc length ``σ`` (m, from the base of the backbone) where the tendon
            terminates, ``0 < end < L``; ``None`` (the default) is the tip ``L``.
    """

    theta: tuple[float, ...]
    distance: tuple[float, ...]
    max_tension: float
    min_length: float | None = None
    max_length: float | None = None
    end: float | None = None

    @property
    def is_straight(self) -> bool:
        return all(c == 0.0 for c in self.theta[1:]) and all(c == 0.0 for c in self.distance[1:])


@dataclass(frozen=True)
class RobotSpec:
    """A tendon-driven continuum robot.

    Attributes:
        name: a label.
        backbone: the elastic rod.
        tendons: ``N ≥ 1`` tendons.
        insertion: whether ``ℓ`` is a degree of freedom.
        insertion_range: ``(ℓ_min, ℓ_max)`` in metres, ``0 < ℓ_min ≤ ℓ_max ≤ L``.
        rotation: whether the base rotation ``β`` is a degree of freedom.
        collision_radius: optional radius (m) for collision checks (the lab's ``radius``).
        source: the file it was loaded from, if any.
    """

    name: str
    backbone: Backbone
    tendons: tuple[Tendon, ...]
    insertion: bool = False
    insertion_range: tuple[float, float] | None = None
    rotation: bool = False
    collision_radius: float | None = None
    source: str | None = field(default=None, compare=False)

    @property
    def n_tendons(self) -> int:
        return len(self.tendons)

    @property
    def n_q(self) -> int:
        """Length of the configuration vector ``[τ_1..τ_N, ℓ?, β?]``."""
        return self.n_tendons + int(self.insertion) + int(self.rotation)

    @property
    def tendon_ends(self) -> tuple[float, ...]:
        """Where each tendon terminates, material arc length ``σ`` (m); ``L`` for the tip."""
        L = self.backbone.length
        return tuple(L if t.end is None else t.end for t in self.tendons)

    @property
    def segments(self) -> tuple[tuple[float, float, tuple[bool, ...]], ...]:
        """The backbone cut at every tendon termination: ``(start, stop, loaded)`` per segment in
        material arc length (m, from the base), ``loaded[i]`` whether tendon ``i`` runs through it
        (``end_i ≥ stop``). One segment ``(0, L, all true)`` when every tendon ends at the tip."""
        ends = self.tendon_ends
        cuts = [0.0, *sorted(set(e for e in ends if e < self.backbone.length)), self.backbone.length]
        return tuple((a, b, tuple(e >= b for e in ends)) for a, b in zip(cuts[:-1], cuts[1:]))

    @property
    def q_names(self) -> list[str]:
        names = [f"tau{i + 1}" for i in range(self.n_tendons)]
        if self.insertion:
            names.append("insertion")
        if self.rotation:
            names.append("rotation")
        return names

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dictionary in the YAML schema (round-trips through :func:`robot_from_dict`)."""
        b = self.backbone
        d: dict[str, Any] = {
            "name": self.name,
            "backbone": {
                "length": b.length,
                "outer_radius": b.outer_radius,
                "inner_radius": b.inner_radius,
                "youngs_modulus": b.youngs_modulus,
                "poisson_ratio": b.poisson_ratio,
                "n_nodes": b.n_nodes,
                "n_colloc": b.n_colloc,
            },
            "tendons": [],
            "insertion": {"enabled": self.insertion},
            "rotation": {"enabled": self.rotation},
        }
        for t in self.tendons:
            td: dict[str, Any] = {
                "theta": list(t.theta),
                "distance": list(t.distance),
                "max_tension": t.max_tension,
            }
            if t.min_length is not None:
                td["min_length"] = t.min_length
            if t.max_length is not None:
                td["max_length"] = t.max_length
            if t.end is not None:
                td["end"] = t.end
            d["tendons"].append(td)
        if self.insertion and self.insertion_range is not None:
            d["insertion"]["min"], d["insertion"]["max"] = self.insertion_range
        if self.collision_radius is not None:
            d["collision_radius"] = self.collision_radius
        return d

    def digest(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`to_dict` (without name): identifies the mechanics."""
        d = self.to_dict()
        d.pop("name")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def with_nodes(self, n_nodes: int) -> "RobotSpec":
        """The same robot with another discretization."""
        return dataclasses.replace(self, backbone=dataclasses.replace(self.backbone, n_nodes=n_nodes))


# ----------------------------------------------------------------------------- validation helpers


class _Ctx:
    """Names the file in error messages."""

    def __init__(self, source: str | None):
        self.source = source or "<dict>"

    def fail(self, fld: str, msg: str) -> ValueError:
        return ValueError(f"{self.source}: field '{fld}': {msg}")

    def table(self, d: Any, fld: str) -> Mapping[str, Any]:
        if not isinstance(d, Mapping):
            raise self.fail(fld, f"expected a table/mapping, got {type(d).__name__}")
        return d

    def check_keys(self, d: Mapping[str, Any], fld: str, allowed: set[str], required: set[str]):
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise self.fail(f"{fld}.{unknown[0]}" if fld else unknown[0], f"unknown field (allowed: {sorted(allowed)})")
        missing = sorted(required - set(d))
        if missing:
            raise self.fail(f"{fld}.{missing[0]}" if fld else missing[0], "missing required field")

    def number(self, v: Any, fld: str, *, positive=False, nonneg=False, le: float | None = None) -> float:
        if isinstance(v, str):  # PyYAML reads 2.1e6 (no dot in the mantissa) as a string
            try:
                v = float(v)
            except ValueError:
                raise self.fail(fld, f"expected a number, got {v!r}") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(fld, f"expected a number, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise self.fail(fld, f"must be finite, got {v!r}")
        if positive and not x > 0:
            raise self.fail(fld, f"must be > 0, got {v!r}")
        if nonneg and not x >= 0:
            raise self.fail(fld, f"must be >= 0, got {v!r}")
        if le is not None and x > le:
            raise self.fail(fld, f"must be <= {le}, got {v!r}")
        return x

    def integer(self, v: Any, fld: str, minimum: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(fld, f"expected an integer, got {v!r}")
        if v < minimum:
            raise self.fail(fld, f"must be >= {minimum}, got {v!r}")
        return int(v)

    def boolean(self, v: Any, fld: str) -> bool:
        if not isinstance(v, bool):
            raise self.fail(fld, f"expected true/false, got {v!r}")
        return v

    def poly(self, v: Any, fld: str) -> tuple[float, ...]:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, (list, tuple)) or len(v) == 0:
            raise self.fail(fld, f"expected a non-empty list of polynomial coefficients, got {v!r}")
        return tuple(self.number(c, f"{fld}[{k}]") for k, c in enumerate(v))


def _poly_eval(c: tuple[float, ...], s: float) -> float:
    return sum(ck * s**k for k, ck in enumerate(c))


def _tendon_end(ctx: _Ctx, v: Any, fld: str, L: float) -> float | None:
    """A tendon's ``end`` (``0 < end ≤ L``); the tip (``end = L``, to rounding) is ``None``, so a
    spec that names it has the same digest as one that does not."""
    if v is None:
        return None
    e = ctx.number(v, fld, positive=True)
    if e > L * (1 + 1e-12):
        raise ctx.fail(fld, f"must be <= the backbone length {L} m, got {v!r}")
    return None if e >= L * (1 - 1e-12) else e


def _finish(ctx: _Ctx, spec: RobotSpec) -> RobotSpec:
    """Cross-field checks."""
    if spec.backbone.inner_radius >= spec.backbone.outer_radius:
        raise ctx.fail("backbone.inner_radius", "must be smaller than the outer radius")
    L = spec.backbone.length
    for i, (t, end) in enumerate(zip(spec.tendons, spec.tendon_ends)):
        # D(σ) must stay positive where the tendon runs (checked on a fine grid).
        for k in range(101):
            if not _poly_eval(t.distance, end * k / 100) > 0:
                raise ctx.fail(f"tendons[{i}].distance", "D(s) must stay > 0 for s in [0, end]")
    if spec.insertion:
        lo, hi = spec.insertion_range  # type: ignore[misc]
        if not (0 < lo <= hi <= L):
            raise ctx.fail("insertion", f"range must satisfy 0 < min <= max <= length ({L}), got [{lo}, {hi}]")
    return spec


# ----------------------------------------------------------------------------- YAML (project format)

_BACKBONE_KEYS = {"length", "outer_radius", "inner_radius", "youngs_modulus", "poisson_ratio", "n_nodes",
                  "length_discretization", "n_colloc"}
_TENDON_KEYS = {"theta", "distance", "max_tension", "min_length", "max_length", "end"}


def robot_from_dict(d: Mapping[str, Any], source: str | None = None) -> RobotSpec:
    """Build and validate a :class:`RobotSpec` from a mapping in the YAML schema.

    Schema (SI units)::

        name: paper_plane            # optional
        backbone:
          length: 0.2                # m
          outer_radius: 0.01         # m
          inner_radius: 0.0          # m, optional
          youngs_modulus: 2.1e6      # Pa
          poisson_ratio: 0.3
          n_nodes: 41                # or length_discretization: 0.005 (m)
          n_colloc: 32               # optional: Chebyshev strain-solve points (0 = every grid point)
        tendons:                     # r = D(s) [sin θ(s), cos θ(s), 0]
          - {theta: [0.0], distance: [0.01], max_tension: 20.0}
          - {theta: [1.5708, 20.0], distance: [0.01], max_tension: 20.0}   # helix, 20 rad/m
          - {theta: [0.0], distance: [0.01], max_tension: 20.0, end: 0.1}  # ends at σ = 0.1 m
        insertion: {enabled: true, min: 0.05, max: 0.2}                    # optional
        rotation: {enabled: true}                                          # optional
        collision_radius: 0.015                                            # optional
    """
    ctx = _Ctx(source)
    d = ctx.table(d, "<root>")
    ctx.check_keys(d, "", {"name", "backbone", "tendons", "insertion", "rotation", "collision_radius"},
                   {"backbone", "tendons"})
    name = d.get("name", Path(source).stem if source else "robot")
    if not isinstance(name, str):
        raise ctx.fail("name", f"expected a string, got {name!r}")
    bb = ctx.table(d["backbone"], "backbone")
    ctx.check_keys(bb, "backbone", _BACKBONE_KEYS, {"length", "outer_radius", "youngs_modulus", "poisson_ratio"})
    L = ctx.number(bb["length"], "backbone.length", positive=True)
    if "n_nodes" in bb and "length_discretization" in bb:
        raise ctx.fail("backbone.n_nodes", "give either n_nodes or length_discretization, not both")
    if "n_nodes" in bb:
        n_nodes = ctx.integer(bb["n_nodes"], "backbone.n_nodes", 2)
    elif "length_discretization" in bb:
        ds = ctx.number(bb["length_discretization"], "backbone.length_discretization", positive=True, le=L)
        n_nodes = max(2, int(round(L / ds)) + 1)
    else:
        n_nodes = 41
    n_colloc = ctx.integer(bb.get("n_colloc", 0), "backbone.n_colloc", 0)
    if n_colloc == 1:
        raise ctx.fail("backbone.n_colloc", "must be 0 (solve at every grid point) or >= 2")
    backbone = Backbone(
        length=L,
        outer_radius=ctx.number(bb["outer_radius"], "backbone.outer_radius", positive=True),
        inner_radius=ctx.number(bb.get("inner_radius", 0.0), "backbone.inner_radius", nonneg=True),
        youngs_modulus=ctx.number(bb["youngs_modulus"], "backbone.youngs_modulus", positive=True),
        poisson_ratio=ctx.number(bb["poisson_ratio"], "backbone.poisson_ratio", nonneg=True, le=0.5),
        n_nodes=n_nodes,
        n_colloc=n_colloc,
    )
    tl = d["tendons"]
    if not isinstance(tl, list) or len(tl) == 0:
        raise ctx.fail("tendons", "expected a non-empty list of tendons")
    tendons = []
    for i, t in enumerate(tl):
        f = f"tendons[{i}]"
        t = ctx.table(t, f)
        ctx.check_keys(t, f, _TENDON_KEYS, {"theta", "distance", "max_tension"})
        tendons.append(Tendon(
            theta=ctx.poly(t["theta"], f + ".theta"),
            distance=ctx.poly(t["distance"], f + ".distance"),
            max_tension=ctx.number(t["max_tension"], f + ".max_tension", positive=True),
            min_length=None if t.get("min_length") is None else ctx.number(t["min_length"], f + ".min_length"),
            max_length=None if t.get("max_length") is None else ctx.number(t["max_length"], f + ".max_length"),
            end=_tendon_end(ctx, t.get("end"), f + ".end", L),
        ))
    ins = ctx.table(d.get("insertion", {"enabled": False}), "insertion")
    ctx.check_keys(ins, "insertion", {"enabled", "min", "max"}, {"enabled"})
    insertion = ctx.boolean(ins["enabled"], "insertion.enabled")
    rng = None
    if insertion:
        rng = (ctx.number(ins.get("min", 0.1 * L), "insertion.min", positive=True),
               ctx.number(ins.get("max", L), "insertion.max", positive=True))
    elif "min" in ins or "max" in ins:
        raise ctx.fail("insertion.min", "insertion range given but insertion is not enabled")
    rot = ctx.table(d.get("rotation", {"enabled": False}), "rotation")
    ctx.check_keys(rot, "rotation", {"enabled"}, {"enabled"})
    cr = d.get("collision_radius")
    spec = RobotSpec(
        name=name,
        backbone=backbone,
        tendons=tuple(tendons),
        insertion=insertion,
        insertion_range=rng,
        rotation=ctx.boolean(rot["enabled"], "rotation.enabled"),
        collision_radius=None if cr is None else ctx.number(cr, "collision_radius", positive=True),
        source=source,
    )
    return _finish(ctx, spec)


def load_robot_yaml(path: str | Path) -> RobotSpec:
    """Load a robot from this project's YAML format (see :func:`robot_from_dict`)."""
    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML: {e}") from None
    return robot_from_dict(d, source=str(path))


# ----------------------------------------------------------------------------- TOML (lab format)


def load_robot_toml(path: str | Path) -> RobotSpec:
    """Load a robot file of the Utah lab's ``tendon_experiments`` code, unchanged.

    ``[backbone_specs]`` (E, length, length_discretization, nu, ri, ro), ``[tendon_robot]``
    (enable_rotation, enable_retraction, radius) and ``[[tendons]]`` (C, D, max_tension, min_length,
    max_length) are read; other top-level tables are ignored. ``enable_retraction`` maps to
    insertion with the range ``[0.05 L, L]`` (the lab's files give no range).
    """
    path = Path(path)
    ctx = _Ctx(str(path))
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    for key in ("backbone_specs", "tendons"):
        if key not in d:
            raise ctx.fail(key, "missing required table")
    bb = ctx.table(d["backbone_specs"], "backbone_specs")
    ctx.check_keys(bb, "backbone_specs", {"E", "length", "length_discretization", "nu", "ri", "ro"},
                   {"E", "length", "nu", "ro"})
    tr = ctx.table(d.get("tendon_robot", {}), "tendon_robot")
    ctx.check_keys(tr, "tendon_robot", {"enable_rotation", "enable_retraction", "radius"}, set())
    tendons = d["tendons"]
    if not isinstance(tendons, list):
        raise ctx.fail("tendons", "expected an array of tables [[tendons]]")
    yd: dict[str, Any] = {
        "name": path.stem,
        "backbone": {
            "length": bb["length"],
            "outer_radius": bb["ro"],
            "inner_radius": bb.get("ri", 0.0),
            "youngs_modulus": bb["E"],
            "poisson_ratio": bb["nu"],
        },
        "tendons": [],
        "insertion": {"enabled": bool(tr.get("enable_retraction", False))},
        "rotation": {"enabled": bool(tr.get("enable_rotation", False))},
    }
    if "length_discretization" in bb:
        yd["backbone"]["length_discretization"] = bb["length_discretization"]
    for i, t in enumerate(tendons):
        t = ctx.table(t, f"tendons[{i}]")
        ctx.check_keys(t, f"tendons[{i}]", {"C", "D", "max_tension", "min_length", "max_length"},
                       {"C", "D", "max_tension"})
        td = {"theta": t["C"], "distance": t["D"], "max_tension": t["max_tension"]}
        for k in ("min_length", "max_length"):
            if k in t:
                td[k] = t[k]
        yd["tendons"].append(td)
    if "radius" in tr:
        yd["collision_radius"] = tr["radius"]
    for k in ("enable_rotation", "enable_retraction"):
        if k in tr:
            ctx.boolean(tr[k], f"tendon_robot.{k}")
    if yd["insertion"]["enabled"]:
        L = ctx.number(bb["length"], "backbone_specs.length", positive=True)
        yd["insertion"].update({"min": 0.05 * L, "max": L})
    # Re-validate with field names of the TOML format in messages.
    try:
        return robot_from_dict(yd, source=str(path))
    except ValueError as e:
        msg = str(e)
        for a, b in (("backbone.outer_radius", "backbone_specs.ro"), ("backbone.inner_radius", "backbone_specs.ri"),
                     ("backbone.youngs_modulus", "backbone_specs.E"), ("backbone.poisson_ratio", "backbone_specs.nu"),
                     ("backbone.length_discretization", "backbone_specs.length_discretization"),
                     ("backbone.length", "backbone_specs.length"), (".theta", ".C"), (".distance", ".D"),
                     ("collision_radius", "tendon_robot.radius")):
            msg = msg.replace(a, b)
        raise ValueError(msg) from None


def load_robot(path: str | Path) -> RobotSpec:
    """Load a robot file by extension: ``.yaml``/``.yml`` (project format) or ``.toml`` (lab format).

    A bare name such as ``paper_plane`` resolves to the shipped ``tdcr_torch/configs/robots/paper_plane.yaml`` (a package
    resource, so it loads from a wheel too).
    """
    p = Path(path)
    if not p.exists() and p.suffix == "" and not p.parent.parts:
        from ..utils.resources import shipped

        found = shipped("robots", f"{p.name}.yaml")
        if found is not None:
            p = found
    if not p.exists():
        raise ValueError(f"{path}: robot file not found")
    if p.suffix.lower() in (".yaml", ".yml"):
        return load_robot_yaml(p)
    if p.suffix.lower() == ".toml":
        return load_robot_toml(p)
    raise ValueError(f"{path}: unknown robot file type '{p.suffix}' (expected .yaml, .yml or .toml)")
