"""``ingest_config.shard<i>.json`` is written once a scene is final, never by a run that fails before that."""
from __future__ import annotations

import os

import pytest
from minimal_dataroot import load_table

from langocc.errors import DataError
from langocc.pipeline.ingest import CONFIG_RECORD, Ingest, IngestConfig


def _break_a_jpeg_of_every_scene(d) -> None:
    samples = {r["token"]: r["scene_token"] for r in load_table(d.root, "sample")}
    broken = set()
    for sd in load_table(d.root, "sample_data"):
        scene = samples.get(sd["sample_token"])
        if sd["is_key_frame"] and sd["filename"].endswith(".jpg") and scene not in broken:
            path = os.path.join(d.root, sd["filename"])
            data = open(path, "rb").read()
            with open(path, "wb") as f:
                f.write(data[: len(data) // 2])
            broken.add(scene)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_run_with_no_final_scene_records_no_options(minimal_copy, tmp_path, workers):
    _break_a_jpeg_of_every_scene(minimal_copy)
    out = tmp_path / "out"
    cfg = IngestConfig(dataroot=minimal_copy.root, version=minimal_copy.version, out_dir=str(out),
                       occ3d_dir=minimal_copy.occ3d_dir, workers=workers)
    with pytest.raises(DataError, match="JPEG|truncated"):
        Ingest(cfg).run()
    assert not (out / CONFIG_RECORD.format(shard_index=0)).exists()
    assert not [n for n in os.listdir(out) if not n.startswith(".")], os.listdir(out)


def test_bad_options_record_nothing(minimal_copy, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(DataError, match="Occ3D folder"):
        Ingest(IngestConfig(dataroot=minimal_copy.root, version=minimal_copy.version, out_dir=str(out),
                            occ3d_dir=str(tmp_path / "no-such-gts")))
    assert not out.exists()
