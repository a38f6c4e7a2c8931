"""Bootstrap confidence intervals of evaluation figures, resampling whole units (scenes, keyframes or queries).

A figure computed from U units (e.g. the geometric IoU of the confusion matrices summed over U keyframes, or the
mAP over the queries of U scenes) gets a percentile interval from B resamples of the units drawn with
replacement::

    theta*_b = statistic(units i_1 .. i_U),  i_k ~ Uniform{0 .. U-1}        b = 1 .. B
    interval = [q_{(1-level)/2}(theta*), q_{(1+level)/2}(theta*)]          (scipy.stats.bootstrap, percentile)

A *paired* interval of ``a - b`` (ours against a baseline on the same units) uses the same resamples for both, so
what the units have in common cancels. Units of one scene are not independent (consecutive keyframes see the same
objects): resampling scenes (a cluster bootstrap) is the honest unit when there are enough of them.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np

from langocc.metrics.occupancy import geometric_iou, mean_iou

DEFAULT_RESAMPLES = 2000
"""Bootstrap resamples B."""


def bootstrap(statistic: Callable[[np.ndarray], float], n_units: int, n_resamples: int = DEFAULT_RESAMPLES,
              level: float = 0.95, seed: int = 0) -> tuple[Optional[float], Optional[float]]:
    """Percentile interval of ``statistic(indices)`` over resampled unit indices (module docstring), computed by
    ``scipy.stats.bootstrap`` on the unit indices; ``(None, None)`` when the statistic is never finite."""
    from scipy.stats import bootstrap as scipy_bootstrap

    if n_units < 1:
        raise ValueError(f"need at least one unit to resample, got {n_units}")

    def stat(idx: np.ndarray) -> float:
        value = statistic(np.asarray(idx, dtype=np.int64))
        return value if np.isfinite(value) else np.nan

    point = stat(np.arange(n_units))
    if not np.isfinite(point):
        return None, None
    if n_units == 1:
        return float(point), float(point)
    res = scipy_bootstrap((np.arange(n_units),), stat, vectorized=False, n_resamples=n_resamples,
                          confidence_level=level, method="percentile", random_state=np.random.default_rng(seed))
    lo, hi = res.confidence_interval
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return None, None
    return float(lo), float(hi)


def confusion_statistic(confusions: np.ndarray, metric: str) -> Callable[[np.ndarray], float]:
    """``indices -> metric(sum_i M_i)`` over per-unit confusion matrices ``(U, 18, 18)``: the Occ3D figures are
    computed from the summed matrix, so a resample sums its units' matrices first. ``metric``: ``geometric_iou``
    or ``miou``."""
    fn = {"geometric_iou": geometric_iou, "miou": mean_iou}[metric]
    conf = np.asarray(confusions, dtype=np.int64)
    return lambda idx: float(fn(conf[idx].sum(axis=0)))


def pooled_mean_statistic(values: Sequence[float], unit_of: Sequence[int]) -> Callable[[np.ndarray], float]:
    """``indices -> mean`` of the finite values of the drawn units, each drawn unit contributing all its values
    (``sum_c S_c / sum_c n_c`` over the drawn clusters c): the mAP over the queries of resampled scenes."""
    vals = np.asarray(values, dtype=np.float64)
    unit = np.asarray(unit_of, dtype=np.int64)
    ok = np.isfinite(vals)
    n_units = int(unit.max()) + 1 if unit.size else 0
    sums = np.bincount(unit[ok], weights=vals[ok], minlength=n_units)
    counts = np.bincount(unit[ok], minlength=n_units).astype(np.float64)

    def stat(idx: np.ndarray) -> float:
        n = counts[idx].sum()
        return float(sums[idx].sum() / n) if n else float("nan")

    return stat


def map_interval(aps: Sequence[float], unit_of: Sequence[int], n_units: int, level: float = 0.95,
                 n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> tuple[Optional[float], Optional[float]]:
    """Interval of the mAP of per-query APs ``aps`` whose queries belong to the units ``unit_of``."""
    if not any(np.isfinite(a) for a in aps):
        return None, None
    return bootstrap(pooled_mean_statistic(aps, unit_of), n_units, n_resamples, level, seed)


def paired_difference(stat_a: Callable[[np.ndarray], float], stat_b: Callable[[np.ndarray], float], n_units: int,
                      level: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
                      seed: int = 0) -> tuple[Optional[float], Optional[float]]:
    """Interval of ``stat_a - stat_b`` with both computed on the same resamples (module docstring)."""
    return bootstrap(lambda idx: stat_a(idx) - stat_b(idx), n_units, n_resamples, level, seed)

