"""A model of how a person traces a curve: personas (deterministic style) and the movement laws.

The scripted demonstrator (:mod:`tdcr_torch.demos.demonstrator`) builds a demonstration in
stages; this module holds the parts that do not need the robot. Each effect, where it comes
from, and the values used (where a value is this project's choice rather than a measured one, it
says so):

**Speed follows curvature: the two-thirds power law.** Tangential speed ``v = K κ^(−β)`` with
``β = 1/3`` (angular speed ``A = K C^(2/3)``): Lacquaniti, Terzuolo & Viviani, "The law relating
the kinematic and figural aspects of drawing movements", *Acta Psychologica* 54 (1983) 115–130;
adult exponents near 1/3 (0.30–0.36 here, one per persona) in Viviani & Schneider, *J. Exp.
Psychol. HPP* 17 (1991) 198–218. The law fails at inflections (``κ → 0``); a floor ``κ0 = 20 /m``
(radius 5 cm, this project's choice) caps the speed there. :func:`power_law_timing`.

**Minimum-jerk segments between via-points.** Where the path has a corner a person stops at
(a diamond's vertices, the start and end) the movement starts and stops with the minimum-jerk
profile ``10τ³ − 15τ⁴ + 6τ⁵`` (Flash & Hogan, *J. Neurosci.* 5 (1985) 1688–1703): a short segment
is one minimum-jerk movement, a long one accelerates and decelerates with the two halves of one
(ramps of ``ramp_s`` per persona, 0.35–0.5 s) and follows the power law in between. The
combination of the two laws is that of Viviani & Flash, *J. Exp. Psychol. HPP* 21 (1995) 32–53.

**Isochrony: small figures are traced relatively slower.** Larger figures are traced faster, so
the duration grows much less than the size (Viviani & McCollum, *Neuroscience* 10 (1983)
211–218): here the speed gain grows as ``K ∝ L^0.2`` with the curve length ``L`` (duration
``∝ L^(0.47)`` for a scaled figure; the exponent is this project's choice within the reported
partial isochrony).

**Corner cutting and overshoot grow with speed and shrink with size.** The hand follows the
intended point through second-order dynamics ``ÿ = ωn² (r − y) − 2 ζ ωn ẏ`` (a quasi-linear
operator model, McRuer & Jex, *IEEE Trans. Human Factors in Electronics* HFE-8 (1967) 231–249,
with an effective lag ``2ζ/ωn`` of 0.25–0.4 s here, larger than their 0.1–0.2 s because a
teleoperated robot on a screen is tracked with visual feedback only; this project's choice).
A loop of curvature ``κ`` traced at angular rate ``ω = v κ`` shrinks by about
``(2ζ² − 1)(ω/ωn)²`` of its radius: with the power law ``ω ∝ κ^(2/3)``, so a 1 cm lobe is
rounded much more than a 4 cm one, and ``ζ < 1`` overshoots after a via-point (1.5–3 %).
Speed–accuracy trade-off in path following: Accot & Zhai, CHI 1997 (the steering law); corner
cutting grows with speed: Pastel, CHI 2006.

**A per-person style.** Each :class:`Persona` has a consistent bias in scale (−5 … +6 %),
aspect (−6 … +8 %) and tilt (−0.06 … +0.10 rad) of the figure about its start, a preferred
drift direction and size (0.8–2.5 mm over a demonstration), its own lag, speed and exponent.
Individual, stable drawing styles: Viviani & Schneider (1991); the sizes are this project's
choice, of the order of the human spread the paper reports (a few mm), set so that the three
personas' eights differ by more than an affine function of the context can absorb (1 mm RMS over
40 demonstrations of the equal mix; with 3 … 5 % and 0.03 … 0.08 rad it was 0.94–1.05 mm
across seeds).

**Context-dependent error from the haptic mapping.** The authors' haptic device was mapped to the
robot by a translation and a 0.5 scale. A stylus device's accuracy falls off towards the edge of
its workspace; here the mapping adds a systematic radial distortion ``γ |p − c| (p − c)`` about
the workspace centre ``c`` (``γ = 0.4 /m``: 1 mm at 5 cm from ``c`` in robot coordinates) and
random error whose RMS grows in proportion to ``|p − c|`` (0.4 mm at 5 cm); both magnitudes are
this project's assumption (no calibration of the authors' device is published).

**Error near the edge of the reachable region.** A person cannot drive the joints faster than
the robot moves: the demonstrator limits each joint's rate (``joint_rate`` × its range per
second), so where the inverse kinematics is ill-conditioned, towards the boundary of the
reachable set (Yoshikawa, "Manipulability of robotic mechanisms", *IJRR* 4 (1985)), the tip lags
the target (see :class:`~tdcr_torch.demos.demonstrator.DemonstratorConfig`).

**Random variation** (scaled by ``level``; the persona's ``noise`` multiplies it):
physiological tremor at 8–12 Hz (Elble & Koller, *Tremor*, Johns Hopkins 1990; 0.15 mm RMS at
the robot tip after the 0.5 mapping), smooth drift, speed modulation, pauses, a start offset.

The ``ideal`` persona traces the ideal curve exactly (no style, no dynamics, no device error).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Persona", "PERSONAS", "persona", "power_law_timing", "track", "curvature", "CURVATURE_FLOOR"]

CURVATURE_FLOOR = 5.0  # 1/m: the power law's speed cap at inflections (radius 20 cm)
ISOCHRONY = 0.2  # K ∝ L^ISOCHRONY
REFERENCE_LENGTH = 0.1  # m: the curve length at which K = tempo


@dataclass(frozen=True)
class Persona:
    """A demonstrator's deterministic style (SI units; see the module docstring).

    Attributes:
        name: registry name, recorded in each demonstration's ``meta``.
        scale, aspect, tilt: figural bias about the start in the task's tangent frame
            (``e1`` scaled by ``scale·√aspect``, ``e2`` by ``scale/√aspect``, then rotated by
            ``tilt`` rad about the normal).
        drift, drift_angle: systematic drift (m, reached at the end of the curve) in the
            direction ``cos(angle) e1 + sin(angle) e2``.
        bandwidth_hz, damping: the tracking dynamics ``ωn = 2π bandwidth_hz``, ``ζ``
            (``bandwidth_hz = inf``: none).
        tempo: the power law's speed gain ``K = v (κ + κ0)^β`` (m^(1−β)/s) for a curve 0.1 m
            long (it grows as ``L^0.2`` with the length ``L``: isochrony).
        beta: the power-law exponent ``β`` (``v ∝ κ^(−β)``).
        max_speed: the tip speed (m/s) the persona does not exceed (on straight stretches).
        ramp_s: half-duration of the minimum-jerk start and stop at via-points (s).
        noise: multiplies the random variation (``level``).
        device: whether the haptic mapping error and the joint-rate limit apply.
    """

    name: str
    scale: float = 1.0
    aspect: float = 1.0
    tilt: float = 0.0
    drift: float = 0.0
    drift_angle: float = 0.0
    bandwidth_hz: float = math.inf
    damping: float = 0.85
    tempo: float = 0.05
    beta: float = 1.0 / 3.0
    max_speed: float = 0.025
    ramp_s: float = 0.4
    noise: float = 1.0
    device: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bandwidth_hz"] = None if math.isinf(self.bandwidth_hz) else self.bandwidth_hz
        return d


PERSONAS: dict[str, Persona] = {p.name: p for p in (
    Persona("ideal", tempo=0.05, noise=0.0, device=False),
    # slow and precise: traces a little small, barely rounds corners
    Persona("careful", scale=0.95, aspect=1.04, tilt=0.04, drift=0.0008, drift_angle=math.radians(200),
            bandwidth_hz=0.75, damping=0.9, tempo=0.042, beta=0.33, max_speed=0.018, ramp_s=0.5, noise=0.7),
    # the middle of the road
    Persona("average", scale=1.0, aspect=0.94, tilt=-0.06, drift=0.0015, drift_angle=math.radians(60),
            bandwidth_hz=0.6, damping=0.85, tempo=0.055, beta=0.33, max_speed=0.022, ramp_s=0.4, noise=1.0),
    # quick: big, wide, tilted, rounds small lobes and overshoots corners
    Persona("hasty", scale=1.06, aspect=1.08, tilt=0.10, drift=0.0025, drift_angle=math.radians(300),
            bandwidth_hz=0.5, damping=0.8, tempo=0.07, beta=0.35, max_speed=0.026, ramp_s=0.35, noise=1.4),
)}


def persona(name: str) -> Persona:
    """A shipped persona by name (``ValueError`` naming ``persona`` otherwise)."""
    if name not in PERSONAS:
        raise ValueError(f"persona: unknown {name!r} (shipped: {sorted(PERSONAS)})")
    return PERSONAS[name]


def curvature(path: Tensor, sigma: float = 1e-3) -> Tensor:
    """Unsigned curvature ``(P,)`` (1/m) of a dense polyline ``(P, 3)`` seen at the scale of a
    hand: the polyline is first smoothed with a Gaussian of ``sigma`` m of arc length (a path on
    a triangle mesh bends only at the mesh's edges), then each vertex's turning angle
    (``atan2``, well conditioned for nearly straight stretches) over the mean adjacent segment
    length."""
    seg = torch.linalg.vector_norm(path[1:] - path[:-1], dim=-1)
    step = float(seg.mean()) if len(seg) else 0.0
    x = path
    if sigma > 0 and step > 0 and len(path) > 3:
        r = max(1, int(math.ceil(3 * sigma / step)))
        k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=path.dtype) * step / sigma) ** 2)
        k = (k / k.sum())[None, None]
        xp = torch.nn.functional.pad(path.T[:, None], (r, r), mode="replicate")  # (3, 1, P + 2r)
        x = torch.nn.functional.conv1d(xp, k)[:, 0].T
    d = x[1:] - x[:-1]
    ln = torch.linalg.vector_norm(d, dim=-1).clamp_min(1e-15)
    cr = torch.linalg.vector_norm(torch.linalg.cross(d[1:], d[:-1]), dim=-1)
    ang = torch.atan2(cr, (d[1:] * d[:-1]).sum(-1))
    k = ang / (0.5 * (ln[1:] + ln[:-1]))
    return torch.cat((k[:1], k, k[-1:]))


def _min_jerk(tau):
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def power_law_timing(path: Tensor, vias: Tensor, p: Persona, dt: float,
                     via_times: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """Arc-length fractions ``(N,)`` of the point reached at ``t = 0, dt, 2 dt, …`` when ``path
    (P, 3)`` is traced with the power law between via-points (arc-length fractions ``vias``)
    and minimum-jerk starts and stops at them (see the module docstring). The last entry is 1.
    With ``via_times``, also the times ``(V + 1,)`` (s) the via-points and the end are reached
    (exact, not rounded to the sampling)."""
    seg = torch.linalg.vector_norm(path[1:] - path[:-1], dim=-1)
    s = torch.cat((torch.zeros(1, dtype=path.dtype), torch.cumsum(seg, 0)))
    L = float(s[-1])
    if L <= 0:
        one = torch.ones(1, dtype=path.dtype)
        return (one, torch.zeros(len(vias) + 1, dtype=path.dtype)) if via_times else one
    kap = curvature(path)
    K = p.tempo * (L / REFERENCE_LENGTH) ** ISOCHRONY  # dw/dt at cruise: v = K (κ + κ0)^(−β)
    dens = torch.maximum((kap + CURVATURE_FLOOR) ** p.beta, torch.tensor(K / p.max_speed, dtype=path.dtype))
    w = torch.cat((torch.zeros(1, dtype=path.dtype), torch.cumsum(0.5 * (dens[1:] + dens[:-1]) * seg, 0)))
    cuts = torch.cat((torch.zeros(1, dtype=path.dtype), vias.to(path.dtype).clamp(0, 1) * L,
                      torch.full((1,), L, dtype=path.dtype)))
    wc = np.interp(cuts.numpy(), s.numpy(), w.numpy())
    pieces, t0, ends = [], 0.0, []
    for a, b in zip(wc[:-1], wc[1:]):
        D = float(b - a)
        if D <= 0:
            ends.append(t0)
            continue
        Tr = p.ramp_s
        d_ramp = K * Tr / 1.875  # a min-jerk half-movement reaching peak speed K in Tr
        if D >= 2 * d_ramp:  # ramp up, cruise at K, ramp down
            Tc = (D - 2 * d_ramp) / K
            T = 2 * Tr + Tc

            def wfun(t, a=a, Tr=Tr, Tc=Tc, d_ramp=d_ramp, T=T):
                up = 2 * d_ramp * _min_jerk(np.clip(t, 0, Tr) / (2 * Tr))
                cr = K * np.clip(t - Tr, 0, Tc)
                dn = 2 * d_ramp * (_min_jerk(0.5 + np.clip(t - Tr - Tc, 0, Tr) / (2 * Tr)) - 0.5)
                return a + up + cr + dn
        else:  # one minimum-jerk movement peaking at K
            T = 1.875 * D / K

            def wfun(t, a=a, D=D, T=T):
                return a + D * _min_jerk(np.clip(t, 0, T) / T)
        pieces.append((t0, T, wfun))
        t0 += T
        ends.append(t0)
    tt = np.arange(0.0, t0 + dt, dt)
    wt = np.empty_like(tt)
    for start, T, f in pieces:
        sel = (tt >= start) & (tt <= start + T + 1e-12)
        wt[sel] = f(tt[sel] - start)
    wt[tt > t0] = wc[-1]
    frac = np.interp(wt, w.numpy(), s.numpy()) / L
    frac[-1] = 1.0
    out = torch.from_numpy(np.maximum.accumulate(frac))
    if via_times:
        return out, torch.tensor(ends, dtype=path.dtype)
    return out


def track(r: Tensor, dt: float, p: Persona) -> Tensor:
    """The hand's path ``(N, 3)`` following the intended points ``r (N, 3)`` sampled every
    ``dt`` s, through ``ÿ = ωn² (r − y) − 2ζωn ẏ`` from rest at ``r[0]`` (exact for a
    piecewise-constant ``r``: a superposition of step responses)."""
    if math.isinf(p.bandwidth_hz):
        return r.clone()
    wn, z = 2 * math.pi * p.bandwidth_hz, p.damping
    if not 0 < z < 1:
        raise ValueError(f"persona {p.name}: damping must be in (0, 1), got {z}")
    N = r.shape[0]
    t = np.arange(N) * dt
    wd = wn * math.sqrt(1 - z * z)
    step = 1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))
    R = r.numpy()
    dr = np.diff(R, axis=0, prepend=R[:1])  # step inputs at each sample
    y = R[0] + np.stack([np.convolve(dr[:, j], step)[:N] for j in range(3)], -1)
    return torch.from_numpy(y)
