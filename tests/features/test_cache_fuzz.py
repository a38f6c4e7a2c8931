"""Random byte flips in the files of a feature cache (fixed seed): every mutation ends in a one-line langocc error
naming the file, or the data read back are identical to the original. Both shard readers are tried: the whole-scene
reader (evaluate, query) and the trainer's record-batch stream."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures.cache import flip_byte, keyframes_digest

from langocc.errors import LangOccError
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.source import CacheSource

FLIPS = 100
SEED = 0


@pytest.fixture(scope="module")
def cache_copy(tiny_cache_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fuzz") / "cache"
    shutil.copytree(tiny_cache_dir, out)
    return out


def _mutations(path: Path, n: int, seed: int):
    """(offset, mask) pairs; the file is flipped for the body of each iteration and restored after it."""
    original = path.read_bytes()
    rng = np.random.default_rng(seed)
    for offset, mask in zip(rng.integers(0, len(original), n), rng.integers(1, 256, n)):
        flip_byte(path, int(offset), int(mask))
        try:
            yield int(offset), int(mask)
        finally:
            path.write_bytes(original)


def _clean_error(exc: LangOccError, path: Path) -> None:
    msg = str(exc)
    assert str(path) in msg and "\n" not in msg, msg


def _read_scene(cache_dir: Path, scene_name: str) -> tuple[str, str]:
    cache = FeatureCache(cache_dir)
    entry = next(e for e in cache.scenes() if e.scene_name == scene_name)
    whole = keyframes_digest(cache.load_scene(entry).keyframes)
    streamed = keyframes_digest(CacheSource(cache, entry.split).iter_keyframes(scene_name))
    return whole, streamed


def test_shard_flips_are_caught_or_harmless(cache_copy):
    entry = FeatureCache(cache_copy).scenes()[0]
    shard = cache_copy / entry.shard
    reference = _read_scene(cache_copy, entry.scene_name)
    assert reference[0] == reference[1]
    errors = 0
    for offset, mask in _mutations(shard, FLIPS, SEED):
        try:
            got = _read_scene(cache_copy, entry.scene_name)
        except LangOccError as exc:
            _clean_error(exc, shard)
            errors += 1
            continue
        assert got == reference, f"flip {mask:#04x} at byte {offset} of {shard.name} changed the data silently"
    assert errors == FLIPS  # every flip changes the shard's checksum: none is read at all


def test_text_table_flips_are_caught_or_harmless(cache_copy):
    path = cache_copy / "text_embeddings.arrow"
    ref = FeatureCache(cache_copy).text_embeddings()
    for offset, mask in _mutations(path, 30, SEED + 1):
        try:
            te = FeatureCache(cache_copy).text_embeddings()
        except LangOccError as exc:
            _clean_error(exc, path)
            continue
        assert te.prompts == ref.prompts and np.array_equal(te.embeddings, ref.embeddings), (offset, mask)


def test_manifest_flips_are_caught_or_harmless(cache_copy):
    path = cache_copy / "manifest.json"
    ref = FeatureCache(cache_copy).manifest
    for offset, mask in _mutations(path, 30, SEED + 2):
        try:
            cache = FeatureCache(cache_copy)
        except LangOccError as exc:
            _clean_error(exc, path)
            continue
        # a flip in the name of the checksum key itself leaves every other value intact
        assert all(cache.manifest.get(k) == v for k, v in ref.items() if k != "checksum"), (offset, mask)
