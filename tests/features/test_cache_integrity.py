"""A corrupt or non-finite cache is never used or sealed: checksums at every read, re-extraction of a changed
shard, one-line errors from the readers, extract-features and train."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner
from fixtures.cache import (
    TINY_CACHE_IMAGE_SIZE, TINY_ORACLE_OPTIONS, flip_byte, relist_file, splitting_num_shards,
)

from langocc.cli.main import cli
from langocc.errors import ConfigError, DataError
from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.feature_cache.writer import ShardWriter
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.train.source import CacheSource


def _cfg(mcap, out, **kw) -> ExtractConfig:
    return ExtractConfig(mcap_dir=str(mcap), out_dir=str(out), teacher="oracle",
                         teacher_options=dict(TINY_ORACLE_OPTIONS), image_size=TINY_CACHE_IMAGE_SIZE, **kw)


def _copy(tiny_cache_dir, tmp_path) -> Path:
    out = tmp_path / "cache"
    shutil.copytree(tiny_cache_dir, out)
    return out


def _one_line(exc_or_text, *names) -> str:
    line = str(exc_or_text)
    assert "\n" not in line and all(str(n) in line for n in names), line
    return line


def _same_scene(a: FeatureCache, b: FeatureCache, name: str) -> None:
    ka, kb = a.load_scene(name).keyframes, b.load_scene(name).keyframes
    assert [k.sample_token for k in ka] == [k.sample_token for k in kb]
    for x, y in zip(ka, kb):
        for ca, cb in zip(x.cameras, y.cameras):
            assert np.array_equal(ca.ray_uv, cb.ray_uv) and np.allclose(ca.feature_map(), cb.feature_map(), atol=0.02)


@pytest.mark.parametrize("target", ["shard", "sidecar"])
def test_a_changed_shard_is_extracted_again_before_the_cache_is_sealed(tiny_mcap_dir, tiny_cache_dir,
                                                                        oracle_teacher, tmp_path, target):
    out = _copy(tiny_cache_dir, tmp_path)
    first, second = FeatureCache(out).scenes()
    path = out / (first.shard if target == "shard" else f"progress/{first.scene_name}.json")
    flip_byte(path, path.stat().st_size // 2)
    if target == "shard":
        with pytest.raises(DataError, match="checksum"):
            FeatureCache(out, verify=True)
    report = run_extraction(_cfg(tiny_mcap_dir, out), teacher=oracle_teacher)
    assert report.written == [first.scene_name] and report.skipped == [second.scene_name] and report.manifest
    _same_scene(FeatureCache(out, verify=True), FeatureCache(tiny_cache_dir), first.scene_name)


def test_another_shares_corrupt_shard_is_not_sealed(tiny_mcap_dir, tiny_cache_dir, oracle_teacher, tmp_path):
    out = _copy(tiny_cache_dir, tmp_path)
    (out / "manifest.json").unlink()
    first, second = FeatureCache(tiny_cache_dir).scenes()
    n = splitting_num_shards([first.scene_name, second.scene_name])
    flip_byte(out / first.shard, 100)
    other = run_extraction(_cfg(tiny_mcap_dir, out, num_shards=n, shard_index=shard_of(second.scene_name, n)),
                           teacher=oracle_teacher)
    assert other.skipped == [second.scene_name] and other.manifest is None and not (out / "manifest.json").exists()
    own = run_extraction(_cfg(tiny_mcap_dir, out, num_shards=n, shard_index=shard_of(first.scene_name, n)),
                         teacher=oracle_teacher)
    assert own.written == [first.scene_name] and own.manifest
    FeatureCache(out, verify=True)


def _with_nan_ray(out: Path, row: int) -> tuple[Path, dict]:
    """Rewrite the first shard with one NaN ray coordinate in ``row`` and list it in the manifest."""
    entry = FeatureCache(out).scenes()[0]
    shard = out / entry.shard
    with pa.memory_map(str(shard)) as src:
        reader = pa.ipc.open_file(src)
        schema, batches = reader.schema, [reader.get_batch(i) for i in range(reader.num_record_batches)]
    table = pa.Table.from_batches(batches)
    uv = table.column("ray_uv").to_pylist()
    uv[row][3] = float("nan")
    table = table.set_column(table.schema.get_field_index("ray_uv"), schema.field("ray_uv"),
                             pa.array(uv, schema.field("ray_uv").type))
    with pa.OSFile(str(shard), "wb") as sink, pa.ipc.new_file(sink, schema) as w:
        for batch in table.to_batches(max_chunksize=batches[0].num_rows):
            w.write_batch(batch)
    relist_file(out, entry.shard)
    return shard, table.slice(row, 1).to_pylist()[0]


def test_a_nan_ray_is_one_line_naming_shard_and_sample(tiny_cache_dir, tmp_path):
    out = _copy(tiny_cache_dir, tmp_path)
    shard, row = _with_nan_ray(out, row=7)
    cache = FeatureCache(out, verify=True)
    with pytest.raises(DataError, match="non-finite ray_uv") as exc:
        cache.load_scene(cache.scenes()[0])
    _one_line(exc.value, shard, row["sample_token"], row["camera"])
    with pytest.raises(DataError, match="non-finite ray_uv") as exc:
        list(CacheSource(cache, row["split"]).iter_keyframes(row["scene_name"]))
    _one_line(exc.value, shard, row["sample_token"])
    cam = FeatureCache(tiny_cache_dir).load_scene(row["scene_name"]).keyframes[0].cameras[0]
    with pytest.raises(ValueError, match="NaN"):
        cam.features_at(np.array([[np.nan, 1.0]]))


def test_the_writer_refuses_a_non_finite_row(tiny_cache_dir, tmp_path):
    entry = FeatureCache(tiny_cache_dir).scenes()[0]
    with pa.memory_map(str(Path(tiny_cache_dir) / entry.shard)) as src:
        rows = pa.ipc.open_file(src).get_batch(0).to_pylist()
    rows[2]["T_ego_cam"] = [float("inf")] + list(rows[2]["T_ego_cam"][1:])
    path = tmp_path / "s.arrow"
    with pytest.raises(DataError, match="non-finite T_ego_cam") as exc:
        with ShardWriter(path, "t", 384, None) as w:
            w.write_keyframe(rows)
    _one_line(exc.value, path, rows[2]["sample_token"], rows[2]["camera"])
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_batch_size_zero_is_refused(tiny_mcap_dir, tmp_path):
    r = CliRunner().invoke(cli, ["extract-features", "--mcap", str(tiny_mcap_dir), "--out", str(tmp_path / "c"),
                                 "--batch-size", "0"])
    assert r.exit_code == 2 and "--batch-size" in r.output and "0" in r.output, r.output
    assert not (tmp_path / "c").exists()
    with pytest.raises(ConfigError, match="--batch-size 0"):
        _cfg(tiny_mcap_dir, tmp_path / "c", batch_size=0)


def test_train_stops_on_a_corrupt_shard_with_one_line(tiny_cache_dir, tmp_path):
    out = _copy(tiny_cache_dir, tmp_path)
    entry = next(e for e in FeatureCache(out).scenes() if e.split == "train")
    flip_byte(out / entry.shard, (out / entry.shard).stat().st_size // 3)
    r = CliRunner().invoke(cli, ["train", "--config", "tiny", "--cache", str(out), "--out", str(tmp_path / "run"),
                                 "--set", "train.max_steps=2", "--set", "train.num_threads=1"])
    assert r.exit_code == 2, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    _one_line(errors[0], out / entry.shard, "checksum")
