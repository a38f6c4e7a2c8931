"""mAP split by query size (:func:`langocc.metrics.map_by_size`); ``benchmarks/results_tables.py by-size``
prints it (tests/benchmarks/test_results_tables.py)."""
import math

import pytest

from langocc.metrics import QueryAP, map_by_size, mean_average_precision


def _q(n_vis: int, ap_vis: float, n_grid: int = None, ap: float = None) -> QueryAP:
    n_grid = n_vis if n_grid is None else n_grid
    return QueryAP(token=f"t{n_vis}", query="q", split="val", ap=ap_vis if ap is None else ap, ap_visible=ap_vis,
                   n_points=10_000, n_in_grid=9_000, n_visible=8_000, n_positive_in_grid=n_grid,
                   n_positive_visible=n_vis)


QUERIES = [_q(50, 0.2), _q(199, 0.4), _q(200, 0.5), _q(999, 0.7), _q(1000, 0.9), _q(0, float("nan")),
           _q(5000, 1.0, n_grid=150, ap=0.3)]


def test_queries_fall_into_half_open_bins_and_nan_aps_are_left_out():
    bins = map_by_size(QUERIES, (200, 1000))
    assert [b[0] for b in bins] == ["< 200", "200-999", ">= 1000"]
    assert [b[2] for b in bins] == [2, 2, 2]
    assert [round(b[1], 6) for b in bins] == [0.3, 0.6, 0.95]
    whole = mean_average_precision([q.ap_visible for q in QUERIES])
    assert sum(m * n for _, m, n in bins) / sum(n for *_, n in bins) == pytest.approx(whole)


def test_in_grid_mode_bins_by_in_grid_positives_and_uses_their_ap():
    bins = map_by_size(QUERIES, (200,), visible=False)
    assert [(b[0], b[2]) for b in bins] == [("< 200", 3), (">= 200", 3)]
    assert bins[0][1] == pytest.approx((0.2 + 0.4 + 0.3) / 3)


def test_an_empty_bin_is_nan_and_no_edges_is_one_bin():
    assert math.isnan(map_by_size(QUERIES, (2, 10))[1][1])
    assert map_by_size(QUERIES, ()) == [("all", pytest.approx(mean_average_precision([q.ap_visible for q in QUERIES])), 6)]
    for bad in ((1000, 200), (200, 200), (1,)):
        with pytest.raises(ValueError, match="increasing integers"):
            map_by_size(QUERIES, bad)
