"""POP-3D reader, Markdown/JSON report, and the query VoxelGrid message."""
import json

import numpy as np
import pytest

from langocc.config import GridConfig
from langocc.errors import DataError
from langocc.metrics import OccupancyAccumulator, query_ap, retrieval_scores
from langocc.pipeline.eval_report import occupancy_header, occupancy_row, render_markdown, write_json
from langocc.pipeline.evaluate import EvaluationResult
from langocc.pipeline.pop3d import read_benchmark
from langocc.pipeline.query import slugify, voxel_grid_message


def _bench(tmp_path):
    root = tmp_path / "retrieval"
    (root / "annotations").mkdir(parents=True)
    (root / "matching_points").mkdir()
    np.save(root / "annotations" / "tok1__retrieval.npy", np.array([0, 1, 1, 0], dtype=np.uint8))
    np.save(root / "matching_points" / "tok1__points.npy", np.array([1, 3]))
    np.save(root / "annotations" / "tok2__retrieval.npy", np.array([1, 0], dtype=np.uint8))
    lines = [
        "token;split;ann_path;pts_path;query",
        "tok1;val;annotations/tok1__retrieval.npy;matching_points/tok1__points.npy;a red hatchback",
        "tok2;val;annotations/tok2__retrieval.npy;matching_points/tok2__points.npy;a tree; with a semicolon",
    ]
    (root / "retrieval_anns_val.csv").write_text("\n".join(lines) + "\n")
    return root


def test_read_benchmark(tmp_path):
    root = _bench(tmp_path)
    entries = read_benchmark(root, "val")
    assert [e.token for e in entries] == ["tok1", "tok2"]
    assert entries[1].query == "a tree; with a semicolon"
    assert entries[0].labels(4).tolist() == [False, True, True, False]
    assert entries[0].visible_indices(4).tolist() == [1, 3]
    assert entries[1].visible_indices() is None
    with pytest.raises(DataError):
        entries[0].labels(5)
    with pytest.raises(DataError):
        entries[0].visible_indices(2)
    with pytest.raises(DataError):
        read_benchmark(root, "test")
    (root / "retrieval_anns_train.csv").write_text("tok1;train;only_three\n")
    with pytest.raises(DataError):
        read_benchmark(root, "train")


def _result():
    from langocc.pipeline.run_modalities import Modalities

    acc = OccupancyAccumulator()
    gt = np.array([0, 4, 4, 11, 17, 17])
    acc.add(np.array([0, 4, 11, 11, 17, 4]), gt)
    q = query_ap(np.array([1, 0, 1]), np.array([0.9, 0.2, 0.8]), np.ones(3, bool), None, "t", "a car", "val")
    mods = Modalities(train=["camera", "2D teacher features", "LiDAR (which pixels are rendered)"], test=["camera"])
    return EvaluationResult("LangOcc (Full)", acc.scores(), 0.1, [{"tau": 0.1, "geometric_iou": 0.8, "miou": 0.5}],
                            retrieval_scores([q]), None, {"split": "val"}, {"json": "x/eval.json"}, modalities=mods)


def test_markdown_table_is_laid_out_like_the_paper(tmp_path):
    r = _result()
    header = occupancy_header()
    assert header[:4] == ["Method", "Train / test", "IoU", "mIoU"] and len(header) == 4 + 17
    row = occupancy_row(r.method, r.occupancy, "C+L / C")
    assert row[1] == "C+L / C" and row[4] == "100.0"  # others: perfect
    assert row[3] == f"{100 * r.occupancy.miou:.2f}"
    md = render_markdown(r)
    assert "| LangOcc (Full) | C+L / C |" in md and "mAP (v)" in md and "| barrier |" in md
    assert "at test time: camera" in md
    p = write_json(r.to_dict(), tmp_path / "eval.json")
    d = json.loads(p.read_text())
    assert d["occupancy"]["per_class_iou"]["barrier"] is None  # nan -> null
    assert d["retrieval"]["map"] == 1.0
    assert d["modalities"]["test"] == ["camera"]


def test_the_mode_label_follows_the_run_config_not_a_fixed_letter():
    r = _result()
    r.modalities.train = ["camera", "2D teacher features"]
    assert "| LangOcc (Full) | C / C |" in render_markdown(r)


def test_query_voxel_grid_layout():
    grid = GridConfig(bounds=(-2.0, -2.0, 0.0, 2.0, 2.0, 1.0), shape=(4, 4, 2))
    sim = np.arange(32, dtype=np.float32).reshape(4, 4, 2) / 32
    dens = np.zeros((4, 4, 2), np.float32)
    dens[1, 2, 1] = 0.9
    msg = voxel_grid_message(sim, dens, grid, 0.5, 1_000_000)
    assert msg.column_count == 4 and msg.row_count == 4 and msg.cell_stride == 12
    rec = np.frombuffer(msg.data, dtype=[("similarity", "<f4"), ("density", "<f4"), ("r", "u1"), ("g", "u1"),
                                         ("b", "u1"), ("a", "u1")]).reshape(2, 4, 4)  # [z, y, x]
    assert rec["density"][1, 2, 1] == pytest.approx(0.9)
    assert rec["similarity"][1, 2, 1] == pytest.approx(sim[1, 2, 1])
    assert np.isnan(rec["similarity"][0, 0, 0]) and rec["a"].sum() == 255
    assert slugify("A metal pole!") == "a_metal_pole" and slugify("???") == "query"
