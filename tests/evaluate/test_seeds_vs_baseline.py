"""``benchmarks/seeds_vs_baseline.py``: seeds of a recipe against a baseline, paired over the queries."""
import json

import numpy as np
import pytest
from fixtures.benchmarks import benchmark_module


@pytest.fixture(scope="module")
def svb():
    with benchmark_module("seeds_vs_baseline") as mod:
        yield mod


def _records(aps, prefix="v"):
    return [{"token": f"{prefix}{i}", "query": "q", "split": "val", "ap": ap, "ap_visible": ap, "n_points": 10,
             "n_in_grid": 10, "n_visible": 10, "n_positive_in_grid": 5, "n_positive_visible": 5}
            for i, ap in enumerate(aps)]


def _eval(path, aps, base=None, prefix="v", order=None):
    path.mkdir(parents=True, exist_ok=True)
    recs = _records(aps, prefix)
    doc = {"occupancy": {"miou": 0.1}, "retrieval": {"per_query": [recs[i] for i in (order or range(len(recs)))]}}
    if base is not None:
        doc["baseline_teacher_projection"] = {"per_query": _records(base, prefix)}
    (path / "eval.json").write_text(json.dumps(doc))
    return path


def test_compare_gives_the_mean_difference_its_interval_and_the_queries_won(svb):
    base = np.array([0.2, 0.4, 0.6, 0.8, 0.5, 0.3])
    runs = np.stack([base + 0.1, base + np.array([0.3, -0.1, 0.2, 0.0, 0.1, 0.1])])
    res = svb.compare(base, runs, n_resamples=2000)
    assert res["n_queries"] == 6 and res["baseline_map_v"] == pytest.approx(base.mean())
    r0, r1, m = res["runs"][0], res["runs"][1], res["mean"]
    assert r0["delta"] == pytest.approx(0.1) and r0["low"] == r0["high"] == pytest.approx(0.1)  # no spread
    assert r0["queries_above"] == 6 and r1["queries_above"] == 4
    assert m["delta"] == pytest.approx((0.1 + runs[1].mean() - base.mean()) / 2)
    assert m["low"] < m["delta"] < m["high"] and m["low"] > 0  # every query's seed-mean is above the baseline
    assert m["sd"] == pytest.approx(np.std([runs[0].mean(), runs[1].mean()], ddof=1))
    lo, hi = svb.paired_interval(np.array([0.5, -0.5, 0.4, -0.4, 0.1, -0.1]), 2000, 0)
    assert lo < 0 < hi  # a difference that is noise: the interval holds 0


def test_the_script_matches_queries_by_token_joins_val_and_test_and_draws(svb, tmp_path, capsys):
    base_v, base_t = [0.2, 0.4, None], [0.5, 0.1]
    a = _eval(tmp_path / "a" / "val", [0.3, 0.5, None], base_v, order=[2, 1, 0])  # another order: matched by token
    _eval(tmp_path / "a" / "test", [0.6, 0.2], base_t, prefix="t")
    b = _eval(tmp_path / "b" / "val", [0.1, 0.5, None])
    _eval(tmp_path / "b" / "test", [0.5, 0.1], prefix="t")
    md, png, js = tmp_path / "t.md", tmp_path / "t.png", tmp_path / "t.json"
    base_spec = f"proj={a}#baseline_teacher_projection+{tmp_path / 'a' / 'test'}#baseline_teacher_projection"
    assert svb.main(["--baseline", base_spec, f"s0={a}+{tmp_path / 'a' / 'test'}", f"s1={b}+{tmp_path / 'b' / 'test'}",
                     "--resamples", "500", "--md", str(md), "--png", str(png), "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    assert out["n_queries"] == 4 and sorted(out["tokens"]) == ["t0", "t1", "v0", "v1"]  # the None query left out
    assert out["runs"][0]["delta"] == pytest.approx(0.1) and out["runs"][1]["delta"] == pytest.approx(0.0)
    rows = md.read_text().splitlines()
    assert rows[2].startswith("| s0 | 40.0 | 1.33x | +10.0 [+10.0, +10.0] | 4 of 4 |")
    assert rows[4].startswith("| **mean of 2** | 35.0 (sd 7.1) | 1.17x | +5.0")
    assert rows[5] == "| proj (baseline) | 30.0 | 1.00x | - | - |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs_are_one_line_naming_the_file_or_token(svb, tmp_path):
    a = _eval(tmp_path / "a", [0.3, 0.5], [0.2, 0.4])
    short = _eval(tmp_path / "short", [0.3])
    with pytest.raises(SystemExit, match=r"short.*no AP for query token v1"):
        svb.main(["--baseline", f"p={a}#baseline_teacher_projection", f"s={short}"])
    with pytest.raises(SystemExit, match=r"query token v0 is already in 's'"):
        svb.main(["--baseline", f"p={a}#baseline_teacher_projection", f"s={a}+{a}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        svb.main(["--baseline", str(a), f"s={a}"])
    with pytest.raises(SystemExit, match="not a readable JSON"):
        svb.main(["--baseline", f"p={tmp_path / 'none.json'}", f"s={a}"])


def test_a_row_name_with_a_plus_stays_one_part(svb, tmp_path):
    """retrieval_ceiling.py rows hold '+' ("t-12..t+12"); a '+' starts a new part only before an existing path."""
    row = "cpu grid, teacher of keyframes t-12..t+12, trilinear"
    val, test = tmp_path / "val.json", tmp_path / "test.json"
    val.write_text(json.dumps({row: {"per_query": _records([0.2, 0.4])}}))
    test.write_text(json.dumps({row: {"per_query": _records([0.6], prefix="t")}}))
    assert svb.split_parts(f"{val}#{row}+{test}#{row}") == [f"{val}#{row}", f"{test}#{row}"]
    assert svb.split_parts(f"{val}+{test}") == [str(val), str(test)]
    name, recs = svb.read_joined(f"avg={val}#{row}+{test}#{row}")
    assert name == "avg" and [q.token for q in recs] == ["v0", "v1", "t0"]


def test_the_scene_bootstrap_draws_whole_scenes(svb):
    """Five copies of each of four scenes' differences: the query bootstrap counts 20 independent queries and is
    too sure; drawing scenes knows there are four. With one query per scene both draw the same thing."""
    d4 = np.array([0.30, -0.10, 0.05, 0.15])
    diff, scenes = np.repeat(d4, 5), np.repeat(np.array(["s0", "s1", "s2", "s3"], dtype=object), 5)
    q_lo, q_hi = svb.paired_interval(diff, 4000, 0)
    s_lo, s_hi = svb.paired_interval(diff, 4000, 0, scenes)
    assert s_lo < q_lo < diff.mean() < q_hi < s_hi
    assert (s_hi - s_lo) > 1.5 * (q_hi - q_lo)
    # unequal scene sizes: the statistic is the mean over queries, not the mean of the scenes' means
    res = svb.compare(np.zeros(3), np.array([[0.3, 0.3, 0.0]]), 2000, 0, np.array(["a", "a", "b"], dtype=object))
    assert res["runs"][0]["delta"] == pytest.approx(0.2) and res["n_scenes"] == 2
    one = np.array([0.5, -0.2, 0.4, 0.1, -0.3, 0.25, 0.0, 0.35])
    lo1, hi1 = svb.paired_interval(one, 4000, 0)
    lo2, hi2 = svb.paired_interval(one, 4000, 0, np.array([f"s{i}" for i in range(8)], dtype=object))
    assert lo2 == pytest.approx(lo1, abs=0.03) and hi2 == pytest.approx(hi1, abs=0.03)


def test_the_script_resamples_scenes_and_needs_the_records_scenes(svb, tmp_path):
    a = _eval(tmp_path / "a", [0.3, 0.5, 0.6, 0.2], [0.2, 0.4, 0.4, 0.3])
    doc = json.loads((a / "eval.json").read_text())
    for row in ("retrieval", "baseline_teacher_projection"):
        for i, q in enumerate(doc[row]["per_query"]):
            q["scene"] = f"scene-{i // 2}"
    (a / "eval.json").write_text(json.dumps(doc))
    md = tmp_path / "t.md"
    assert svb.main(["--baseline", f"p={a}#baseline_teacher_projection", f"s={a}", "--resample", "scenes",
                     "--resamples", "500", "--md", str(md)]) == 0
    assert "interval over the 2 scenes of the 4 queries" in md.read_text().splitlines()[0]
    old = _eval(tmp_path / "old", [0.3, 0.5], [0.2, 0.4])  # records written before they carried a scene
    with pytest.raises(SystemExit, match=r"p=.*old.*query token v0 has no scene"):
        svb.main(["--baseline", f"p={old}#baseline_teacher_projection", f"s={old}", "--resample", "scenes"])
