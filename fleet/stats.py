"""Aggregate statistics for honest reporting: stratified percentile bootstrap, IQM (as rliable, in numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Estimate:
    """A point estimate and its confidence interval."""

    value: float
    lo: float
    hi: float

    def fmt(self, scale: float = 1.0, unit: str = "") -> str:
        return f"{scale * self.value:.1f}{unit} [{scale * self.lo:.1f}, {scale * self.hi:.1f}]"


def bootstrap_mean(values: np.ndarray, strata: np.ndarray | None = None, reps: int = 2000, conf: float = 0.95,
                   seed: int = 0) -> Estimate:
    """Mean of ``values`` with a percentile CI that resamples with replacement within each stratum.

    Stratifying (by map and robot count) keeps every resample's mix of maps the same as the data's, so
    the interval reflects the spread within maps, not which maps a resample happened to draw.
    """
    values = np.asarray(values, dtype=np.float64)
    strata = np.zeros(len(values), dtype=int) if strata is None else np.asarray(strata)
    rng = np.random.default_rng(seed)
    groups = [values[strata == s] for s in np.unique(strata)]
    resampled = np.concatenate([g[rng.integers(0, len(g), size=(reps, len(g)))] for g in groups], axis=1)
    lo, hi = np.percentile(resampled.mean(axis=1), [50 * (1 - conf), 50 * (1 + conf)])
    return Estimate(float(values.mean()), float(lo), float(hi))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (the lowest and highest quarter trimmed, as scipy's trim_mean)."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    cut = int(0.25 * len(x))
    return float(x[cut: len(x) - cut].mean())
