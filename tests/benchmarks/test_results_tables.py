"""``benchmarks/results_tables.py``: evaluations side by side, mAP (v) by query size, seeds against a baseline."""
import json
from pathlib import Path

import numpy as np
import pytest
from fixtures.benchmarks import benchmark_module

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def rt():
    with benchmark_module("results_tables") as mod:
        yield mod


def _records(pairs, prefix="v"):
    """Per-query records of ``(visible positives, AP)`` pairs, tokens ``{prefix}{i}``."""
    return [{"token": f"{prefix}{i}", "query": "q", "split": "val", "ap": ap, "ap_visible": ap, "n_points": 10,
             "n_in_grid": 10, "n_visible": 10, "n_positive_in_grid": n, "n_positive_visible": n}
            for i, (n, ap) in enumerate(pairs)]


def _eval(path: Path, aps, base=None, prefix="v", order=None) -> Path:
    """A folder with an eval.json holding ``aps`` as its retrieval rows (and ``base`` as its teacher projection)."""
    path.mkdir(parents=True, exist_ok=True)
    recs = _records([(5, ap) for ap in aps], prefix)
    doc = {"occupancy": {"miou": 0.1}, "retrieval": {"per_query": [recs[i] for i in (order or range(len(recs)))]}}
    if base is not None:
        doc["baseline_teacher_projection"] = {"per_query": _records([(5, ap) for ap in base], prefix)}
    (path / "eval.json").write_text(json.dumps(doc))
    return path


# ------------------------------------------------------------------------------------------------------- evals
def _full_eval(path: Path, *, retrieval: bool) -> Path:
    ev = {"tau": 0.1, "occupancy": {"geometric_iou": 0.25, "miou": 0.0625},
          "tau_sweep": [{"tau": 0.1, "geometric_iou": 0.25}, {"tau": 0.3, "geometric_iou": 0.5},
                        {"tau": 0.5, "geometric_iou": 0.375}]}
    if retrieval:
        ev["retrieval"] = {"map": 0.3, "map_visible": 0.305}
        ev["baseline_teacher_projection"] = {"map_visible": 0.822}
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps(ev))
    return path


def test_evals_reads_each_figure_and_marks_what_an_evaluation_lacks(rt, tmp_path, capsys):
    a = _full_eval(tmp_path / "a", retrieval=True)
    b = _full_eval(tmp_path / "b", retrieval=False)
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert rt.main(["evals", f"lifted={a}", f"plain={b / 'eval.json'}", "--md", str(md), "--png", str(png)]) == 0
    rows = md.read_text().splitlines()
    assert rows[2] == "| lifted | 25.00 (0.1) | 50.00 (0.3) | 6.25 | 30.0 | 30.5 | 82.2 |"
    assert rows[3] == "| plain | 25.00 (0.1) | 50.00 (0.3) | 6.25 | - | - | - |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == PNG


def test_evals_of_a_folder_without_an_evaluation_is_one_line_naming_it(rt, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"empty/eval.json: not a readable JSON file"):
        rt.main(["evals", f"x={tmp_path / 'empty'}"])
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(SystemExit, match=r"other.json: not an eval.json"):
        rt.main(["evals", f"x={tmp_path / 'other.json'}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        rt.main(["evals", str(tmp_path)])


# ----------------------------------------------------------------------------------------------------- by-size
def test_by_size_reads_evaluations_and_their_baseline_rows_side_by_side(rt, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "eval.json").write_text(json.dumps({
        "occupancy": {"miou": 0.1}, "retrieval": {"per_query": _records([(50, 0.1), (3000, 0.5), (0, None)])},
        "baseline_teacher_projection": {"per_query": _records([(50, 0.3), (3000, 0.9), (0, None)])}}))
    rows_json = tmp_path / "rows.json"
    rows_json.write_text(json.dumps({"2D head": {"per_query": _records([(50, 0.2)])}}))
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert rt.main(["by-size", f"ours={run}", f"projection={run / 'eval.json'}#baseline_teacher_projection",
                    f"2D={rows_json}#2D head", "--edges", "200", "--md", str(md), "--png", str(png)]) == 0
    rows = md.read_text().splitlines()
    assert rows[0] == "| run | mAP (v) | < 200 (n = 1) | >= 200 (n = 1) |"
    assert rows[2] == "| ours | 30.0 | 10.0 | 50.0 |"
    assert rows[3] == "| projection | 60.0 | 30.0 | 90.0 |"
    assert rows[4] == "| 2D | 20.0 | 20.0 | - (n = 0) |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == PNG


def test_by_size_bad_specs_are_one_line_naming_the_file_and_the_rows_it_has(rt, tmp_path):
    rows_json = tmp_path / "rows.json"
    rows_json.write_text(json.dumps({"teacher projection": {"per_query": _records([(50, 0.3)])}}))
    with pytest.raises(SystemExit, match=r"rows.json: name one of its rows as PATH#ROW; "
                                         r"it has \['teacher projection'\]"):
        rt.main(["by-size", f"x={rows_json}"])
    with pytest.raises(SystemExit, match=r"no per-query row 'nope'"):
        rt.main(["by-size", f"x={rows_json}#nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"empty/eval.json: not a readable JSON file"):
        rt.main(["by-size", f"x={tmp_path / 'empty'}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        rt.main(["by-size", str(rows_json)])
    with pytest.raises(SystemExit, match=r"--edges '1000,200'"):
        rt.main(["by-size", f"x={rows_json}#teacher projection", "--edges", "1000,200"])


# ------------------------------------------------------------------------------------------------------- seeds
def test_compare_gives_the_mean_difference_its_interval_and_the_queries_won(rt):
    base = np.array([0.2, 0.4, 0.6, 0.8, 0.5, 0.3])
    runs = np.stack([base + 0.1, base + np.array([0.3, -0.1, 0.2, 0.0, 0.1, 0.1])])
    res = rt.compare(base, runs, n_resamples=2000)
    assert res["n_queries"] == 6 and res["baseline_map_v"] == pytest.approx(base.mean())
    r0, r1, m = res["runs"][0], res["runs"][1], res["mean"]
    assert r0["delta"] == pytest.approx(0.1) and r0["low"] == r0["high"] == pytest.approx(0.1)  # no spread
    assert r0["queries_above"] == 6 and r1["queries_above"] == 4
    assert m["delta"] == pytest.approx((0.1 + runs[1].mean() - base.mean()) / 2)
    assert m["low"] < m["delta"] < m["high"] and m["low"] > 0  # every query's seed-mean is above the baseline
    assert m["sd"] == pytest.approx(np.std([runs[0].mean(), runs[1].mean()], ddof=1))
    lo, hi = rt.paired_interval(np.array([0.5, -0.5, 0.4, -0.4, 0.1, -0.1]), 2000, 0)
    assert lo < 0 < hi  # a difference that is noise: the interval holds 0


def test_seeds_matches_queries_by_token_joins_val_and_test_and_draws(rt, tmp_path, capsys):
    base_v, base_t = [0.2, 0.4, None], [0.5, 0.1]
    a = _eval(tmp_path / "a" / "val", [0.3, 0.5, None], base_v, order=[2, 1, 0])  # another order: matched by token
    _eval(tmp_path / "a" / "test", [0.6, 0.2], base_t, prefix="t")
    b = _eval(tmp_path / "b" / "val", [0.1, 0.5, None])
    _eval(tmp_path / "b" / "test", [0.5, 0.1], prefix="t")
    md, png, js = tmp_path / "t.md", tmp_path / "t.png", tmp_path / "t.json"
    base_spec = f"proj={a}#baseline_teacher_projection+{tmp_path / 'a' / 'test'}#baseline_teacher_projection"
    assert rt.main(["seeds", "--baseline", base_spec, f"s0={a}+{tmp_path / 'a' / 'test'}",
                    f"s1={b}+{tmp_path / 'b' / 'test'}", "--resamples", "500", "--md", str(md), "--png", str(png),
                    "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    assert out["n_queries"] == 4 and sorted(out["tokens"]) == ["t0", "t1", "v0", "v1"]  # the None query left out
    assert out["runs"][0]["delta"] == pytest.approx(0.1) and out["runs"][1]["delta"] == pytest.approx(0.0)
    rows = md.read_text().splitlines()
    assert rows[2].startswith("| s0 | 40.0 | 1.33x | +10.0 [+10.0, +10.0] | 4 of 4 |")
    assert rows[4].startswith("| **mean of 2** | 35.0 (sd 7.1) | 1.17x | +5.0")
    assert rows[5] == "| proj (baseline) | 30.0 | 1.00x | - | - |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == PNG


def test_seeds_bad_inputs_are_one_line_naming_the_file_or_token(rt, tmp_path):
    a = _eval(tmp_path / "a", [0.3, 0.5], [0.2, 0.4])
    short = _eval(tmp_path / "short", [0.3])
    with pytest.raises(SystemExit, match=r"short.*no AP for query token v1"):
        rt.main(["seeds", "--baseline", f"p={a}#baseline_teacher_projection", f"s={short}"])
    with pytest.raises(SystemExit, match=r"query token v0 is already in 's'"):
        rt.main(["seeds", "--baseline", f"p={a}#baseline_teacher_projection", f"s={a}+{a}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        rt.main(["seeds", "--baseline", str(a), f"s={a}"])
    with pytest.raises(SystemExit, match="not a readable JSON"):
        rt.main(["seeds", "--baseline", f"p={tmp_path / 'none.json'}", f"s={a}"])


def test_the_scene_bootstrap_draws_whole_scenes(rt):
    """Five copies of each of four scenes' differences: the query bootstrap counts 20 independent queries and is
    too sure; drawing scenes knows there are four. With one query per scene both draw the same thing."""
    d4 = np.array([0.30, -0.10, 0.05, 0.15])
    diff, scenes = np.repeat(d4, 5), np.repeat(np.array(["s0", "s1", "s2", "s3"], dtype=object), 5)
    q_lo, q_hi = rt.paired_interval(diff, 4000, 0)
    s_lo, s_hi = rt.paired_interval(diff, 4000, 0, scenes)
    assert s_lo < q_lo < diff.mean() < q_hi < s_hi
    assert (s_hi - s_lo) > 1.5 * (q_hi - q_lo)
    # unequal scene sizes: the statistic is the mean over queries, not the mean of the scenes' means
    res = rt.compare(np.zeros(3), np.array([[0.3, 0.3, 0.0]]), 2000, 0, np.array(["a", "a", "b"], dtype=object))
    assert res["runs"][0]["delta"] == pytest.approx(0.2) and res["n_scenes"] == 2
    one = np.array([0.5, -0.2, 0.4, 0.1, -0.3, 0.25, 0.0, 0.35])
    lo1, hi1 = rt.paired_interval(one, 4000, 0)
    lo2, hi2 = rt.paired_interval(one, 4000, 0, np.array([f"s{i}" for i in range(8)], dtype=object))
    assert lo2 == pytest.approx(lo1, abs=0.03) and hi2 == pytest.approx(hi1, abs=0.03)


def test_seeds_resamples_scenes_and_needs_the_records_scenes(rt, tmp_path):
    a = _eval(tmp_path / "a", [0.3, 0.5, 0.6, 0.2], [0.2, 0.4, 0.4, 0.3])
    doc = json.loads((a / "eval.json").read_text())
    for row in ("retrieval", "baseline_teacher_projection"):
        for i, q in enumerate(doc[row]["per_query"]):
            q["scene"] = f"scene-{i // 2}"
    (a / "eval.json").write_text(json.dumps(doc))
    md = tmp_path / "t.md"
    assert rt.main(["seeds", "--baseline", f"p={a}#baseline_teacher_projection", f"s={a}", "--resample", "scenes",
                    "--resamples", "500", "--md", str(md)]) == 0
    assert "interval over the 2 scenes of the 4 queries" in md.read_text().splitlines()[0]
    sceneless = _eval(tmp_path / "sceneless", [0.3, 0.5], [0.2, 0.4])  # records without a scene
    with pytest.raises(SystemExit, match=r"p=.*sceneless.*query token v0 has no scene"):
        rt.main(["seeds", "--baseline", f"p={sceneless}#baseline_teacher_projection", f"s={sceneless}",
                 "--resample", "scenes"])
