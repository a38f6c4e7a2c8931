"""The boxes behind /markers/annotations: sample_annotation rows with their categories, checked on load, and part of
the ingest fingerprint (a changed box re-ingests its scene only)."""
from __future__ import annotations

import json
import shutil

import pytest

from langocc.errors import DataError
from langocc.pipeline.ingest import Ingest, IngestConfig
from langocc.pipeline.nuscenes.annotations import AnnotationIndex, boxes_digest
from langocc.pipeline.nuscenes.tables import NuScenesTables

VERSION = "v1.0-synth"


def _copy(tiny_dataroot, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(tiny_dataroot, root, ignore=shutil.ignore_patterns("gts", "retrieval"))
    return root


def _edit(root, table, edit) -> None:
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


def test_boxes_by_keyframe(tiny_dataroot):
    tables = NuScenesTables(str(tiny_dataroot), VERSION)
    index = AnnotationIndex(tables)
    anns = tables.rows("sample_annotation")
    names = {c["token"]: c["name"] for c in tables.rows("category")}
    category = {i["token"]: names[i["category_token"]] for i in tables.rows("instance")}
    first = anns[0]
    boxes = index.boxes(first["sample_token"])
    assert [b["token"] for b in boxes] == [a["token"] for a in anns if a["sample_token"] == first["sample_token"]]
    assert boxes[0] == {"token": first["token"], "instance_token": first["instance_token"],
                        "category": category[first["instance_token"]], "translation": first["translation"],
                        "size": first["size"], "rotation": first["rotation"]}
    assert index.boxes("no such sample") == []
    digest = boxes_digest({first["sample_token"]: boxes})
    moved = [dict(boxes[0], translation=[boxes[0]["translation"][0] + 1e-9, *boxes[0]["translation"][1:]])] + boxes[1:]
    assert boxes_digest({first["sample_token"]: moved}) != digest == boxes_digest({first["sample_token"]: list(boxes)})


@pytest.mark.parametrize("table, edit, message", [
    ("sample_annotation", lambda rows: rows[0].update(instance_token="nope"), "dangling token 'nope'"),
    ("sample_annotation", lambda rows: rows[0].update(size=[1.0, float("nan"), 1.0]), "field size is"),
    ("sample_annotation", lambda rows: rows[0].pop("rotation"), "has no field 'rotation'"),
    ("instance", lambda rows: rows[0].update(category_token="nope"), "category_token 'nope'"),
])
def test_bad_annotation_rows_are_one_line(tiny_dataroot, tmp_path, table, edit, message):
    root = _copy(tiny_dataroot, tmp_path)
    _edit(root, table, edit)
    with pytest.raises(DataError, match=message) as err:
        Ingest(IngestConfig(dataroot=str(root), version=VERSION, out_dir=str(tmp_path / "out")))
    assert str(root / VERSION) in str(err.value) and "\n" not in str(err.value)


def test_a_changed_box_reingests_its_scene_only(tiny_dataroot, tmp_path):
    root = _copy(tiny_dataroot, tmp_path)
    out = tmp_path / "out"
    cfg = IngestConfig(dataroot=str(root), version=VERSION, out_dir=str(out))
    assert Ingest(cfg).run().written == ["synth-0001", "synth-0002"]
    tables = NuScenesTables(str(root), VERSION)
    second = {s["token"] for s in tables.rows("sample")
              if s["scene_token"] == tables.scene_by_name()["synth-0002"]["token"]}

    def move(rows):
        row = next(r for r in rows if r["sample_token"] in second)
        row["translation"] = [row["translation"][0] + 0.5, *row["translation"][1:]]

    _edit(root, "sample_annotation", move)
    report = Ingest(cfg).run()
    assert report.skipped == ["synth-0001"] and report.written == ["synth-0002"]
