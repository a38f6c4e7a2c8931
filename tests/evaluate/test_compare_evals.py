"""``benchmarks/compare_evals.py``: several ``eval.json`` side by side (table, bars), missing figures as '-'."""
import json
from pathlib import Path

import pytest
from fixtures.benchmarks import benchmark_module


@pytest.fixture(scope="module")
def compare_evals():
    with benchmark_module("compare_evals") as mod:
        yield mod


def _eval(path: Path, *, retrieval: bool) -> Path:
    ev = {"tau": 0.1, "occupancy": {"geometric_iou": 0.25, "miou": 0.0625},
          "tau_sweep": [{"tau": 0.1, "geometric_iou": 0.25}, {"tau": 0.3, "geometric_iou": 0.5},
                        {"tau": 0.5, "geometric_iou": 0.375}]}
    if retrieval:
        ev["retrieval"] = {"map": 0.3, "map_visible": 0.305}
        ev["baseline_teacher_projection"] = {"map_visible": 0.822}
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps(ev))
    return path


def test_the_table_reads_each_figure_and_marks_what_an_evaluation_lacks(compare_evals, tmp_path, capsys):
    a = _eval(tmp_path / "a", retrieval=True)
    b = _eval(tmp_path / "b", retrieval=False)
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert compare_evals.main([f"lifted={a}", f"plain={b / 'eval.json'}", "--md", str(md), "--png", str(png)]) == 0
    rows = md.read_text().splitlines()
    assert rows[2] == "| lifted | 25.00 (0.1) | 50.00 (0.3) | 6.25 | 30.0 | 30.5 | 82.2 |"
    assert rows[3] == "| plain | 25.00 (0.1) | 50.00 (0.3) | 6.25 | - | - | - |"
    assert capsys.readouterr().out.startswith(rows[0])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_folder_without_an_evaluation_is_one_line_naming_it(compare_evals, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"empty/eval.json: not a readable eval.json"):
        compare_evals.main([f"x={tmp_path / 'empty'}"])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        compare_evals.main([str(tmp_path)])
