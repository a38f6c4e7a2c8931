"""The trainer's view of the feature cache: scene lengths for planning, and one scene's keyframes streamed in
time order, one Arrow record batch (= one keyframe's camera rows) at a time.

Reading batch by batch (instead of :meth:`FeatureCache.load_scene`, which decodes a whole scene) is what keeps the
trainer's memory at the temporal window: the keyframes behind the window are garbage as soon as it moves on.
"""
from __future__ import annotations

from typing import Iterator

import pyarrow as pa

from langocc.errors import ConfigError, DataError
from langocc.pipeline.feature_cache import CachedKeyframe, FeatureCache
from langocc.pipeline.feature_cache.reader import keyframes_from_table
from langocc.pipeline.feature_cache.schema import check_shard_schema

from .stream import SceneLength


class CacheSource:
    """Scenes of one split of a :class:`FeatureCache`, read lazily (see the module docstring)."""

    def __init__(self, cache: FeatureCache, split: str):
        self.cache = cache
        self.split = split
        self.entries = {e.scene_name: e for e in cache.scenes() if e.split == split}
        if not self.entries:
            have = sorted({e.split for e in cache.scenes()})
            raise ConfigError(f"{cache.cache_dir}: no scenes of split {split!r} (the cache has: "
                              f"{', '.join(have) or 'nothing'}); set data.split")
        self.n_rows_read = 0

    def lengths(self) -> list[SceneLength]:
        return [SceneLength(e.scene_name, e.n_keyframes) for e in self.entries.values()]

    def iter_keyframes(self, scene_name: str) -> Iterator[CachedKeyframe]:
        """Keyframes of one scene in time order; each camera row is decoded when its record batch is reached."""
        entry = self.entries[scene_name]
        path = self.cache.check_shard(entry)  # its bytes against the manifest's checksum, before any parsing
        meta = self.cache.meta
        n = 0
        pending = None
        try:
            with pa.memory_map(str(path)) as src:
                reader = pa.ipc.open_file(src)
                smeta = check_shard_schema(reader.schema, path)
                if smeta["langocc.teacher_id"] != meta.teacher_id or int(smeta["langocc.feature_dim"]) != \
                        meta.feature_dim:
                    raise DataError(f"{path}: shard of teacher {smeta['langocc.teacher_id']} "
                                    f"L={smeta['langocc.feature_dim']} does not match the manifest "
                                    f"({meta.teacher_id}, L={meta.feature_dim})")
                for i in range(reader.num_record_batches):
                    batch = reader.get_batch(i)
                    self.n_rows_read += batch.num_rows
                    for kf in keyframes_from_table(pa.Table.from_batches([batch]), meta.feature_dim, str(path)):
                        if pending is not None and kf.sample_token == pending.sample_token:
                            pending.cameras.extend(kf.cameras)  # a keyframe split over two record batches
                            continue
                        if pending is not None:
                            n += 1
                            yield pending
                        pending = kf
        except (pa.ArrowInvalid, OSError) as exc:
            raise DataError(f"{path}: unreadable Arrow shard ({exc})") from exc
        if pending is not None:
            n += 1
            yield pending
        if n != entry.n_keyframes:
            raise DataError(f"{path}: {n} keyframes, manifest says {entry.n_keyframes}")
