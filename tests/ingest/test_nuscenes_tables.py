"""The nuScenes table reader on its own: splits, indexing, shard assignment."""
from __future__ import annotations

import json
import os

import pytest

from langocc.errors import DataError
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.nuscenes.splits import SplitResolver, official_splits
from langocc.pipeline.nuscenes.tables import TABLE_NAMES, NuScenesTables


def test_official_split_lists_are_complete():
    s = official_splits()
    assert (len(s["train"]), len(s["val"]), len(s["test"]), len(s["mini_train"]), len(s["mini_val"])) == (700, 150, 150, 8, 2)
    assert not set(s["train"]) & set(s["val"])
    assert set(s["mini_train"]) | set(s["mini_val"]) <= set(s["train"]) | set(s["val"])


def test_split_sources(tmp_path):
    trainval = SplitResolver(str(tmp_path), "v1.0-trainval")  # no splits.json: the official lists
    assert (trainval.split_of("scene-0001"), trainval.split_of("scene-0003"), trainval.split_of("scene-0077")) == ("train", "val", "test")
    mini = SplitResolver(str(tmp_path), "v1.0-mini")
    assert (mini.split_of("scene-0061"), mini.split_of("scene-0103"), mini.split_of("scene-0001")) == ("mini_train", "mini_val", "unknown")
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["scene-0003"], "val": ["a"]}))
    own = SplitResolver(str(tmp_path), "v1.0-trainval")
    assert (own.split_of("scene-0003"), own.split_of("a"), own.split_of("scene-0001")) == ("train", "val", "unknown")
    (tmp_path / "splits.json").write_text("[1, 2")
    with pytest.raises(DataError, match="splits.json"):
        SplitResolver(str(tmp_path), "v1.0-trainval")


def test_tables_index_and_lookups(minimal_root):
    t = NuScenesTables(minimal_root.root, minimal_root.version)
    t.validate()
    assert len(t.rows("scene")) == 2 and t.get("scene", "scene-1")["name"] == "scene-0001"
    sd = t.rows("sample_data")[0]
    cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"])
    assert t.get("sensor", cs["sensor_token"])["channel"] in ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "LIDAR_TOP")
    with pytest.raises(DataError, match="nope.*sample.json"):
        t.get("sample", "nope")
    assert set(TABLE_NAMES) <= {f[:-5] for f in os.listdir(os.path.join(minimal_root.root, minimal_root.version))}


def test_duplicate_token_is_an_error(minimal_copy):
    path = os.path.join(minimal_copy.root, minimal_copy.version, "sensor.json")
    rows = json.load(open(path))
    rows.append(dict(rows[0]))
    json.dump(rows, open(path, "w"))
    with pytest.raises(DataError, match="duplicate token"):
        NuScenesTables(minimal_copy.root, minimal_copy.version).validate()


def test_shard_assignment_is_deterministic_and_covers_all():
    names = [f"scene-{i:04d}" for i in range(200)]
    shards = [shard_of(n, 4) for n in names]
    assert shards == [shard_of(n, 4) for n in names] and set(shards) == {0, 1, 2, 3}
    assert all(shard_of(n, 1) == 0 for n in names)
