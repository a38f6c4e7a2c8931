"""Resume after an interrupted run, shard splitting, and every bad-input path: one-line errors, nothing half-written."""
from __future__ import annotations

import hashlib

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner
from fixtures.cache import TINY_CACHE_IMAGE_SIZE, TINY_ORACLE_OPTIONS, relist_file, splitting_num_shards

from langocc.cli.main import cli
from langocc.errors import ConfigError, DataError, SchemaMismatchError
from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.teachers.oracle import OracleTeacher
from langocc.reducer import Reducer


def _cfg(mcap, out, **kw) -> ExtractConfig:
    return ExtractConfig(mcap_dir=str(mcap), out_dir=str(out), teacher="oracle", teacher_options=dict(TINY_ORACLE_OPTIONS),
                         image_size=TINY_CACHE_IMAGE_SIZE, **kw)


def _shard_digests(cache_dir) -> dict[str, str]:
    """sha256 of every shard (digests, not bytes: a failing comparison stays readable and fast)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((Path(cache_dir) / "shards").glob("*.arrow"))}


def _reference_digests(mcap, tmp_path) -> dict[str, str]:
    """Shards of one uninterrupted extraction made in this test's own process state (float results of the
    teacher can depend on torch's thread count, which other tests in the session may have changed)."""
    ref = tmp_path / "reference"
    assert run_extraction(_cfg(mcap, ref)).manifest
    return _shard_digests(ref)


class _Crash(RuntimeError):
    pass


class CrashingOracle(OracleTeacher):
    """The oracle, crashing in its n-th forward call (simulates a killed job)."""

    def __init__(self, base: OracleTeacher, crash_at: int):
        self.__dict__.update(base.__dict__)
        self.calls, self.crash_at = 0, crash_at

    def forward(self, prepared):
        self.calls += 1
        if self.calls == self.crash_at:
            raise _Crash("simulated interruption")
        return super().forward(prepared)


class NaNOracle(OracleTeacher):
    """The oracle, returning a NaN cell in its second forward call."""

    def __init__(self, base: OracleTeacher):
        self.__dict__.update(base.__dict__)
        self.calls = 0

    def forward(self, prepared):
        self.calls += 1
        out = super().forward(prepared)
        if self.calls == 2:
            out[0, 0, 0, 0] = np.nan
        return out


def _no_partial_files(out: Path) -> None:
    assert not list(out.rglob("*.tmp-*"))


def test_interrupted_run_resumes_to_identical_shards(tiny_mcap_dir, tiny_cache_dir, oracle_teacher, tmp_path):
    out = tmp_path / "cache"
    n_kf = FeatureCache(tiny_cache_dir).scenes()[0].n_keyframes
    with pytest.raises(_Crash):  # crash in the second scene: scene 1 complete, scene 2 half done
        run_extraction(_cfg(tiny_mcap_dir, out), teacher=CrashingOracle(oracle_teacher, crash_at=n_kf + 2))
    _no_partial_files(out)
    assert not (out / "manifest.json").exists()
    assert len(list((out / "shards").glob("*.arrow"))) == 1 and len(list((out / "progress").glob("*.json"))) == 1
    with pytest.raises(DataError, match="incomplete"):
        FeatureCache(out)
    report = run_extraction(_cfg(tiny_mcap_dir, out), teacher=oracle_teacher)
    assert len(report.skipped) == 1 and len(report.written) == 1 and report.manifest
    assert _shard_digests(out) == _reference_digests(tiny_mcap_dir, tmp_path)
    again = run_extraction(_cfg(tiny_mcap_dir, out), teacher=oracle_teacher)  # nothing left to do
    assert not again.written and len(again.skipped) == 2
    FeatureCache(out, verify=True)


def test_shards_split_across_workers(tiny_mcap_dir, tiny_cache_dir, oracle_teacher, tmp_path):
    out = tmp_path / "cache"
    names = [e.scene_name for e in FeatureCache(tiny_cache_dir).scenes()]
    n = splitting_num_shards(names)
    first = run_extraction(_cfg(tiny_mcap_dir, out, num_shards=n, shard_index=shard_of(names[0], n)),
                           teacher=oracle_teacher)
    second = run_extraction(_cfg(tiny_mcap_dir, out, num_shards=n, shard_index=shard_of(names[1], n)),
                            teacher=oracle_teacher)
    assert (first.written, second.written) == ([names[0]], [names[1]])
    assert first.manifest is None and second.manifest  # written by the run that completes the last scene
    assert _shard_digests(out) == _reference_digests(tiny_mcap_dir, tmp_path)


def test_nan_features_write_nothing(tiny_mcap_dir, oracle_teacher, tmp_path):
    out = tmp_path / "cache"
    with pytest.raises(DataError, match="NaN/inf"):
        run_extraction(_cfg(tiny_mcap_dir, out), teacher=NaNOracle(oracle_teacher))
    _no_partial_files(out)
    assert not list((out / "shards").glob("*.arrow")) and not (out / "manifest.json").exists()


def test_other_schema_version_is_refused(tiny_cache_dir, tmp_path):
    out = tmp_path / "cache"
    shutil.copytree(tiny_cache_dir, out)
    shard = sorted((out / "shards").glob("*.arrow"))[0]
    with pa.memory_map(str(shard)) as src:
        table = pa.ipc.open_file(src).read_all()
    meta = dict(table.schema.metadata)
    meta[b"langocc.schema_version"] = b"2"
    with pa.OSFile(str(shard), "wb") as sink, pa.ipc.new_file(sink, table.schema.with_metadata(meta)) as w:
        w.write_table(table)
    cache = FeatureCache(out)
    with pytest.raises(DataError, match=f"{shard}: .*manifest.json says"):  # not the file the manifest lists
        cache.load_scene(cache.scenes()[0])
    with pytest.raises(DataError, match="manifest.json says"):
        FeatureCache(out, verify=True)
    relist_file(out, f"shards/{shard.name}")  # a cache written so
    cache = FeatureCache(out, verify=True)
    with pytest.raises(SchemaMismatchError, match="schema version 2"):
        cache.load_scene(cache.scenes()[0])
    relist_file(out, f"shards/{shard.name}", schema_version=2)
    with pytest.raises(SchemaMismatchError):
        FeatureCache(out)


def test_reducer_of_another_space_is_refused(tiny_mcap_dir, oracle_teacher, tmp_path):
    wrong = Reducer(U=np.eye(512, 16, dtype=np.float32), teacher_id="maskclip:ViT-B-16:x", vocabulary_hash="v")
    path = wrong.save(tmp_path / "r512.pt")
    out = tmp_path / "cache"
    with pytest.raises(ConfigError, match="L=512"):
        run_extraction(_cfg(tiny_mcap_dir, out, reducer=str(path)), teacher=oracle_teacher)
    assert not out.exists()
    right_dim = Reducer(U=np.eye(384, 16, dtype=np.float32), teacher_id="maskclip:ViT-B-16:x", vocabulary_hash="v")
    with pytest.raises(ConfigError, match="fitted on teacher maskclip"):
        run_extraction(_cfg(tiny_mcap_dir, out, reducer=str(right_dim.save(tmp_path / "r384.pt"))),
                       teacher=oracle_teacher)


@pytest.mark.slow
def test_reducer_of_another_space_cli(tiny_mcap_dir, tmp_path):
    wrong = Reducer(U=np.eye(512, 16, dtype=np.float32), teacher_id="maskclip:ViT-B-16:x", vocabulary_hash="v")
    path = wrong.save(tmp_path / "r512.pt")
    out = tmp_path / "cache"
    result = CliRunner().invoke(cli, ["extract-features", "--mcap", str(tiny_mcap_dir), "--out", str(out),
                                      "--image-size", "64x112", "--stride", "8", "--reducer", str(path)])
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "L=512" in errors[0] and "L=384" in errors[0]
    assert not out.exists() or not list(out.rglob("*.arrow"))


def test_reducer_load_rejects_junk(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"nope")
    with pytest.raises(DataError, match="not a readable reducer"):
        Reducer.load(junk)


def test_oracle_refuses_data_without_instance_images(tiny_dataroot, oracle_teacher, tmp_path):
    """A dataroot without synthetic/ (like real nuScenes): ingest works, the oracle refuses with one line."""
    from langocc.pipeline.ingest import Ingest, IngestConfig

    root = tmp_path / "root"
    shutil.copytree(tiny_dataroot, root, ignore=shutil.ignore_patterns("synthetic", "retrieval", "gts"))
    mcap = tmp_path / "mcap"
    Ingest(IngestConfig(dataroot=str(root), version="v1.0-synth", out_dir=str(mcap))).run()
    out = tmp_path / "cache"
    with pytest.raises(DataError, match="instance"):
        run_extraction(_cfg(mcap, out), teacher=oracle_teacher)
    _no_partial_files(out)
    assert not list(out.rglob("*.arrow")) or not list((out / "shards").glob("*.arrow"))


def test_cli_errors_are_one_line(tiny_mcap_dir, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not weights")
    result = CliRunner().invoke(cli, ["extract-features", "--mcap", str(tiny_mcap_dir), "--out", str(tmp_path / "c"),
                                      "--teacher", "maskclip", "--checkpoint", str(junk)])
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "not a readable checkpoint" in errors[0]
    with pytest.raises(ConfigError, match="shard-index"):
        _cfg(tiny_mcap_dir, tmp_path / "c", num_shards=2, shard_index=2)


def test_the_prefetch_end_marker_waits_for_a_consumer_slower_than_a_second():
    """The producer thread's end marker must wait for room in its full queue: a consumer that first drains it more
    than a second after the producer finished (a loaded machine) still sees the end, and does not block forever."""
    import threading
    import time

    from langocc.pipeline.extract_features import _Worker

    def produce(put):
        put("only item")

    worker = _Worker(produce, maxsize=1, name="test-prefetch")
    worker.start()
    time.sleep(1.5)  # the queue is full with the item; the end marker waits for room
    got: list = []
    reader = threading.Thread(target=lambda: got.extend(worker.items()), daemon=True)
    reader.start()
    reader.join(timeout=10.0)
    assert not reader.is_alive() and got == ["only item"]
    worker.join(timeout=5.0)
    assert not worker.is_alive()
