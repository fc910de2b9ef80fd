"""Paired statistics for the reports' claims: per dataset seed differences, their 95 %
confidence intervals and a verdict that cannot contradict them.

Two models of one cell meet the same dataset seed (the same training demonstrations and test
contexts), so a claim compares them seed by seed: each model's score on a seed is the mean over
its test contexts and network initialisations (initialisations are averaged inside the seed, so
seeds, the independent replicates, and initialisations are kept apart), and the claim's
statistic is the mean of the per-seed differences with a Student-t interval over the seeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["T975", "t975", "Paired", "seed_means", "paired", "trend", "verdict", "equivalent"]

#: two-sided 95 % quantiles of Student's t, by degrees of freedom 1..30
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t975(df: int) -> float:
    """The two-sided 95 % Student-t quantile for ``df`` degrees of freedom (normal beyond 30)."""
    if df < 1:
        return math.inf
    return T975[df - 1] if df <= len(T975) else 1.96


@dataclass(frozen=True)
class Paired:
    """``mean`` of per-seed values (m, or m per doubling of D for a trend), the 95 % interval
    ``lo, hi`` and the number of seeds ``n`` (an interval needs ``n ≥ 2``)."""

    mean: float
    lo: float
    hi: float
    n: int

    def text(self, scale: float = 1e3, unit: str = "mm") -> str:
        return f"{scale * self.mean:+.2f} {unit} [{scale * self.lo:+.2f}, {scale * self.hi:+.2f}] (n = {self.n})"


def _interval(x: np.ndarray) -> Paired:
    n = int(x.size)
    m = float(x.mean()) if n else math.nan
    if n < 2:
        return Paired(m, -math.inf, math.inf, n)
    h = t975(n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return Paired(m, m - h, m + h, n)


def seed_means(rows, task: str, model: str, arch: str, D: int) -> dict[int, float]:
    """``dataset_seed -> mean score (m)`` over test contexts and initialisations of one
    (task, model, arch, D) of the report's rows (dicts with ``score_m`` and ``dataset_seed``)."""
    by: dict[int, list[float]] = {}
    for r in rows:
        if (r["task"], r["model"], r["arch"], int(r["n_demos"])) == (task, model, arch, D):
            by.setdefault(int(r["dataset_seed"]), []).append(float(r["score_m"]))
    return {s: float(np.mean(v)) for s, v in by.items()}


def paired(a: dict[int, float], b: dict[int, float]) -> Paired:
    """``a − b`` over the seeds both have (per-seed means of :func:`seed_means`)."""
    common = sorted(set(a) & set(b))
    return _interval(np.array([a[s] - b[s] for s in common], dtype=np.float64))


def trend(by_d: dict[int, dict[int, float]]) -> Paired:
    """The trend of a score over D: per seed, the least-squares slope of the score against
    ``log2 D`` over every D the seed has (m per doubling of D), then its interval over seeds."""
    seeds = sorted(set.intersection(*(set(v) for v in by_d.values()))) if by_d else []
    Ds = sorted(by_d)
    if len(Ds) < 2:
        return Paired(math.nan, -math.inf, math.inf, 0)
    x = np.log2(np.array(Ds, dtype=np.float64))
    x = x - x.mean()
    slopes = [float((x * np.array([by_d[D][s] for D in Ds])).sum() / (x * x).sum()) for s in seeds]
    return _interval(np.array(slopes, dtype=np.float64))


def verdict(ps: list[Paired], below: bool = True, margin: float = 0.0) -> str:
    """``holds`` when every interval lies on the claimed side of ``margin`` (``below``: the
    claim is that each statistic is < ``margin``; else > ``margin``), ``does not hold`` when any
    lies wholly on the other side, ``inconclusive`` otherwise."""
    if not ps:
        return "inconclusive"
    if below:
        if any(p.lo > margin for p in ps):
            return "does not hold"
        return "holds" if all(p.hi < margin for p in ps) else "inconclusive"
    if any(p.hi < margin for p in ps):
        return "does not hold"
    return "holds" if all(p.lo > margin for p in ps) else "inconclusive"


def equivalent(p: Paired, margin: float) -> str:
    """An equivalence claim (``|difference| < margin``): ``holds`` when the interval lies inside
    ``(−margin, margin)``, ``does not hold`` when it lies wholly outside, ``inconclusive`` otherwise."""
    if -margin < p.lo and p.hi < margin:
        return "holds"
    if p.lo >= margin or p.hi <= -margin:
        return "does not hold"
    return "inconclusive"
