"""Seed statistics for a study: mean ± standard deviation, paired differences and their 95 %
intervals.

A difference is paired by seed (model A of seed s minus model B of seed s), which removes the
part of the seed-to-seed spread the two models share (the world, the data order, the init
stream). Its interval is Student's t over the seeds (the default: with 3-5 seeds a bootstrap
over seeds has only a handful of distinct resamples) or a seeded percentile bootstrap.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["Summary", "PairedDiff", "summarize", "paired_difference", "t_quantile_975"]

# Two-sided 95 % quantiles of Student's t, t_{0.975, df} for df = 1 … 30 (standard tables).
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)


def t_quantile_975(df: int) -> float:
    if df < 1:
        raise ValueError("t quantile needs df >= 1")
    if df <= len(_T975):
        return _T975[df - 1]
    return 1.959964 + 2.4 / df  # within 0.002 of the exact value from df 31 up


@dataclass(frozen=True)
class Summary:
    n: int
    mean: float
    std: float  # sample standard deviation (n − 1); 0 for one value

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def summarize(values: Sequence[float]) -> Summary:
    v = [float(x) for x in values]
    if not v:
        raise ValueError("no values to summarize")
    m = sum(v) / len(v)
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return Summary(len(v), m, s)


@dataclass(frozen=True)
class PairedDiff:
    seeds: list[int]
    diffs: list[float]  # a − b per seed
    mean: float
    std: float
    low: float | None  # 95 % interval of the mean difference (None with one seed)
    high: float | None
    method: str  # "t" | "bootstrap"

    @property
    def excludes_zero(self) -> bool:
        return self.low is not None and self.high is not None and (self.low > 0 or self.high < 0)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["excludes_zero"] = self.excludes_zero
        return d


def paired_difference(a: dict[int, float], b: dict[int, float], *, method: str = "t",
                      resamples: int = 10000, seed: int = 0) -> PairedDiff:
    """Per-seed ``a[s] − b[s]`` over the seeds both have, mean, sd and a 95 % interval."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("the two models share no seed")
    d = [float(a[s]) - float(b[s]) for s in seeds]
    s = summarize(d)
    low = high = None
    if len(d) > 1:
        if method == "t":
            half = t_quantile_975(len(d) - 1) * s.std / math.sqrt(len(d))
            low, high = s.mean - half, s.mean + half
        elif method == "bootstrap":
            rng = random.Random(seed)
            means = sorted(sum(rng.choice(d) for _ in d) / len(d) for _ in range(resamples))
            low, high = means[int(0.025 * resamples)], means[min(resamples - 1, int(0.975 * resamples))]
        else:
            raise ValueError(f"interval method must be t or bootstrap, got {method!r}")
    return PairedDiff(seeds, d, s.mean, s.std, low, high, method)
