"""mAP split by query size (:func:`langocc.metrics.map_by_size`) and ``benchmarks/retrieval_by_size.py``."""
import json
import math

import pytest
from fixtures.benchmarks import benchmark_module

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
    assert map_by_size(QUERIES, ()) == [(">= 1", pytest.approx(mean_average_precision([q.ap_visible for q in QUERIES])), 6)]
    for bad in ((1000, 200), (200, 200), (1,)):
        with pytest.raises(ValueError, match="increasing integers"):
            map_by_size(QUERIES, bad)


@pytest.fixture(scope="module")
def by_size():
    with benchmark_module("retrieval_by_size") as mod:
        yield mod


def _records(pairs):
    return [{"token": str(i), "query": "q", "split": "val", "ap": ap, "ap_visible": ap, "n_points": 10,
             "n_in_grid": 10, "n_visible": 10, "n_positive_in_grid": n, "n_positive_visible": n}
            for i, (n, ap) in enumerate(pairs)]


def test_the_script_reads_evaluations_and_ceiling_rows_side_by_side(by_size, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "eval.json").write_text(json.dumps({
        "occupancy": {"miou": 0.1}, "retrieval": {"per_query": _records([(50, 0.1), (3000, 0.5), (0, None)])},
        "baseline_teacher_projection": {"per_query": _records([(50, 0.3), (3000, 0.9), (0, None)])}}))
    ceiling = tmp_path / "ceiling.json"
    ceiling.write_text(json.dumps({"teacher projection": {"per_query": _records([(50, 0.3), (3000, 0.9)])},
                                   "2D head": {"per_query": _records([(50, 0.2)])}}))
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert by_size.main([f"ours={run}", f"projection={run / 'eval.json'}#baseline_teacher_projection",
                         f"2D={ceiling}#2D head", "--edges", "200", "--md", str(md), "--png", str(png)]) == 0
    rows = md.read_text().splitlines()
    assert rows[0] == "| run | mAP (v) | < 200 (n = 1) | >= 200 (n = 1) |"
    assert rows[2] == "| ours | 30.0 | 10.0 | 50.0 |"
    assert rows[3] == "| projection | 60.0 | 30.0 | 90.0 |"
    assert rows[4] == "| 2D | 20.0 | 20.0 | - (n = 0) |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_specs_are_one_line_naming_the_file_and_the_rows_it_has(by_size, tmp_path):
    ceiling = tmp_path / "ceiling.json"
    ceiling.write_text(json.dumps({"teacher projection": {"per_query": _records([(50, 0.3)])}}))
    with pytest.raises(SystemExit, match=r"ceiling.json: name one of its rows as PATH#ROW; it has \['teacher projection'\]"):
        by_size.main([f"x={ceiling}"])
    with pytest.raises(SystemExit, match=r"no per-query row 'nope'"):
        by_size.main([f"x={ceiling}#nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"empty/eval.json: not a readable JSON file"):
        by_size.main([f"x={tmp_path / 'empty'}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        by_size.main([str(ceiling)])
    with pytest.raises(SystemExit, match=r"--edges '1000,200'"):
        by_size.main([f"x={ceiling}#teacher projection", "--edges", "1000,200"])
