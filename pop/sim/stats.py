"""Paired statistics of two predictors run on the same scenarios (issue 17): McNemar's exact
test on per-scenario collision outcomes, and bootstrap intervals of mean differences."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class McNemar:
    only_a: int  # scenarios where only A had the event (e.g. a collision)
    only_b: int  # scenarios where only B had it
    p_value: float  # two-sided exact (binomial on the discordant pairs)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> McNemar:
    """McNemar's exact test of paired outcomes ``a[i]``, ``b[i]`` (same scenario ``i``):
    under the null each discordant scenario is A-only or B-only with probability 1/2."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes differ in length: {len(a)} and {len(b)}")
    only_a = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    only_b = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return McNemar(0, 0, 1.0)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return McNemar(only_a, only_b, min(1.0, 2.0 * tail))


def paired_bootstrap(
    a: Sequence[float], b: Sequence[float], samples: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """Mean of ``b - a`` over the paired scenarios and its 95 % percentile interval from
    ``samples`` resamples of the scenarios (seeded: the same inputs give the same interval)."""
    diff = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    if diff.shape != (len(a),) or len(diff) == 0:
        raise ValueError("paired_bootstrap needs two equally long, non-empty sequences")
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), size=(samples, len(diff)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(diff.mean()), float(low), float(high)
