"""POP-3D open-vocabulary retrieval metrics (average precision per query, mean over queries).

Each benchmark sample is one LiDAR sweep, one text query and a binary label per LiDAR point. A method gives
every point a score; per query

* ``score = (cos(f_point, t_query) + 1) / 2`` (:func:`similarity_to_score`),
* ``AP = sum_k (R_k - R_{k-1}) P_k`` over the score-sorted points (``sklearn.metrics.average_precision_score``),

computed twice: over the points inside the voxel grid ("mAP", as LangOcc restricts POP-3D's benchmark) and over
the points that are inside the grid and visible in a camera (``matching_points``; "mAP (v)").
``mAP = mean`` of the per-query APs.

Two details follow the authors' ``tools/eval_open_vocab.py`` (what the paper's figures use) by default:

* a query with no positive point among the scored points has AP 0 (what ``average_precision_score`` returns
  then) and counts in the mean (``no_positive="zero"``; ``"nan"`` leaves it out instead);
* "inside the grid" is strict on both sides, ``lo < p < hi`` per axis (``strict=True``; ``False``:
  ``lo <= p < hi``).

An AP of nan means "not scored" (e.g. the teacher projection's in-grid AP) and is left out of every mean.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import numpy as np
from sklearn.metrics import average_precision_score

NO_POSITIVE_RULES = ("zero", "nan")
"""AP of a query without a positive point: ``zero`` (the authors', counted in the mean) | ``nan`` (left out)."""


def similarity_to_score(cos: np.ndarray) -> np.ndarray:
    """Map a cosine similarity in [-1, 1] to a retrieval score in [0, 1]: ``(cos + 1) / 2``."""
    return (np.asarray(cos, dtype=np.float64) + 1.0) / 2.0


def points_in_grid(points: np.ndarray, bounds: Sequence[float], strict: bool = True) -> np.ndarray:
    """Boolean ``(N,)`` for ``(N, 3)`` points in the grid's frame: ``bounds[:3] < p < bounds[3:]`` per axis
    (``strict``, the authors' test), else ``bounds[:3] <= p < bounds[3:]``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    lo = np.asarray(bounds[:3], dtype=np.float64)
    hi = np.asarray(bounds[3:6], dtype=np.float64)
    above = points[:, :3] > lo if strict else points[:, :3] >= lo
    return np.all(above & (points[:, :3] < hi), axis=1)


def average_precision(labels: np.ndarray, scores: np.ndarray, no_positive: str = "zero") -> float:
    """Average precision of ``scores`` (N,) for binary ``labels`` (N,) via sklearn; without a positive label (N = 0
    included) 0.0 (``no_positive="zero"``, sklearn's value and the authors') or nan (``"nan"``)."""
    if no_positive not in NO_POSITIVE_RULES:
        raise ValueError(f"no_positive must be one of {', '.join(NO_POSITIVE_RULES)}, got {no_positive!r}")
    labels = np.asarray(labels).astype(bool).ravel()
    scores = np.asarray(scores, dtype=np.float64).ravel()
    if labels.shape != scores.shape:
        raise ValueError(f"labels {labels.shape} and scores {scores.shape} differ in length")
    if not labels.any():
        return 0.0 if no_positive == "zero" else float("nan")
    return float(average_precision_score(labels, scores))


@dataclass
class QueryAP:
    """AP of one benchmark sample (one query on one LiDAR sweep)."""

    token: str
    query: str
    split: str
    ap: float
    """AP over in-grid points (0, or nan with ``no_positive="nan"``, when none of them is positive)."""
    ap_visible: float
    """AP over in-grid points visible in a camera (0, or nan, when none of them is positive)."""
    n_points: int
    n_in_grid: int
    n_visible: int
    n_positive_in_grid: int
    n_positive_visible: int
    scene: str = ""
    """Scene of the sample ("" when unknown): the unit a scene-level bootstrap resamples."""


def query_ap(
    labels: np.ndarray,
    scores: np.ndarray,
    in_grid: np.ndarray,
    visible_idx: Optional[np.ndarray],
    token: str = "",
    query: str = "",
    split: str = "",
    scene: str = "",
    no_positive: str = "zero",
) -> QueryAP:
    """Both APs of one sample (``no_positive``: see :func:`average_precision`).

    Args:
        labels: ``(N,)`` binary label per LiDAR point.
        scores: ``(N,)`` score per point (higher = more likely the query).
        in_grid: ``(N,)`` bool, point inside the voxel grid.
        visible_idx: indices of the points visible in at least one camera (POP-3D ``matching_points``);
            None = all points count as visible.
        token, query, split, scene: copied into the record (``scene`` lets a bootstrap resample whole scenes).
    """
    labels = np.asarray(labels).astype(bool).ravel()
    scores = np.asarray(scores, dtype=np.float64).ravel()
    in_grid = np.asarray(in_grid, dtype=bool).ravel()
    n = labels.shape[0]
    if scores.shape[0] != n or in_grid.shape[0] != n:
        raise ValueError(f"labels ({n}), scores ({scores.shape[0]}) and in_grid ({in_grid.shape[0]}) differ in length")
    visible = np.ones(n, dtype=bool)
    if visible_idx is not None:
        visible_idx = np.asarray(visible_idx, dtype=np.int64).ravel()
        if visible_idx.size and (visible_idx.min() < 0 or visible_idx.max() >= n):
            raise ValueError(f"visible point index out of range [0, {n})")
        visible = np.zeros(n, dtype=bool)
        visible[visible_idx] = True
    vis = visible & in_grid
    return QueryAP(
        token=token,
        query=query,
        split=split,
        ap=average_precision(labels[in_grid], scores[in_grid], no_positive),
        ap_visible=average_precision(labels[vis], scores[vis], no_positive),
        n_points=int(n),
        n_in_grid=int(in_grid.sum()),
        n_visible=int(vis.sum()),
        n_positive_in_grid=int((labels & in_grid).sum()),
        n_positive_visible=int((labels & vis).sum()),
        scene=scene,
    )


def mean_average_precision(aps: Sequence[float]) -> float:
    """Mean of the finite APs (nan entries, "not scored", left out); nan if there is none."""
    a = np.asarray(list(aps), dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def map_by_size(per_query: Sequence[QueryAP], edges: Sequence[int] = (200, 1000), *,
                visible: bool = True) -> list[tuple[str, float, int]]:
    """mAP per query-size bin: the queries are binned by their positive count ``n`` (``n_positive_visible`` for
    mAP (v), else ``n_positive_in_grid``) into ``[0, e_1), [e_1, e_2), ..., [e_k, inf)`` for ``edges = (e_1 < ... <
    e_k)``, and each bin's ``mAP = mean`` of its finite APs (:func:`mean_average_precision`; a query without a
    positive, AP 0, falls into the first bin).

    Returns ``(label, mAP, number of queries with a finite AP)`` per bin, labels like ``"< 200"``, ``"200-999"``,
    ``">= 1000"`` (``"all"`` without edges). The bins' count-weighted mean is the set's mAP: the split only says
    where the AP is."""
    edges = [int(e) for e in edges]
    if any(e < 2 for e in edges) or edges != sorted(set(edges)):
        raise ValueError(f"size edges must be increasing integers >= 2, got {list(edges)}")
    sized = [((q.n_positive_visible, q.ap_visible) if visible else (q.n_positive_in_grid, q.ap)) for q in per_query]
    sized = [(n, ap) for n, ap in sized if ap is not None and np.isfinite(ap)]
    out = []
    for lo, hi in zip([0] + edges, edges + [None]):
        aps = [ap for n, ap in sized if n >= lo and (hi is None or n < hi)]
        label = ("all" if lo == 0 else f">= {lo}") if hi is None else (f"< {hi}" if lo == 0 else f"{lo}-{hi - 1}")
        out.append((label, mean_average_precision(aps), len(aps)))
    return out


@dataclass
class RetrievalScores:
    """mAP over all in-grid points and over visible points, plus every query's APs."""

    map: float
    map_visible: float
    n_queries: int
    n_without_positive: int
    """Queries with no positive in-grid point (AP 0 in mAP under the authors' rule; left out with "nan")."""
    per_query: list[QueryAP]

    def to_dict(self) -> dict:
        def f(x):
            return None if isinstance(x, float) and np.isnan(x) else x

        return {
            "map": f(self.map),
            "map_visible": f(self.map_visible),
            "n_queries": self.n_queries,
            "n_without_positive": self.n_without_positive,
            "per_query": [{k: f(v) for k, v in asdict(q).items()} for q in self.per_query],
        }


def retrieval_scores(per_query: Sequence[QueryAP]) -> RetrievalScores:
    """Aggregate per-query APs into mAP and mAP (v)."""
    per_query = list(per_query)
    return RetrievalScores(
        map=mean_average_precision([q.ap for q in per_query]),
        map_visible=mean_average_precision([q.ap_visible for q in per_query]),
        n_queries=len(per_query),
        n_without_positive=sum(1 for q in per_query if q.n_positive_in_grid == 0),
        per_query=per_query,
    )
