"""Writing the feature cache: one Arrow IPC (zstd) shard per scene, the text table, sidecars and the manifest.

Every file is written to ``<name>.tmp-<pid>`` and ``os.replace``d into place. A scene's shard is complete once its
sidecar ``progress/<scene>.json`` (rows, bytes, sha256, xxh3_128) exists; the manifest is written last, only when
every scene of the MCAP dir has a complete shard. Sidecars and the manifest carry a checksum of their own content
(:func:`~langocc.pipeline.feature_cache.io.json_checksum`).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pyarrow as pa

from langocc.errors import DataError
from langocc.pipeline.feature_cache.io import file_checksums, tmp_name, with_checksum, write_json_atomic
from langocc.pipeline.feature_cache.schema import (
    FEATURE_ENCODING, IPC_OPTIONS, MANIFEST, PROGRESS_DIR, SCHEMA_NAME, SCHEMA_VERSION, SHARD_DIR, row_schema,
    shard_metadata, text_schema,
)


class ShardWriter:
    """Writes one scene shard: ``write_keyframe(rows)`` per keyframe (one record batch), then ``close()``.

    Use as a context manager: an exception aborts and removes the temp file, so no partial shard remains.
    """

    def __init__(self, path: Path, teacher_id: str, feature_dim: int, reducer_id: Optional[str]):
        self.path = Path(path)
        self.tmp = tmp_name(self.path)
        self.schema = row_schema(shard_metadata(teacher_id, feature_dim, reducer_id))
        self._sink = pa.OSFile(str(self.tmp), "wb")
        self._writer = pa.ipc.new_file(self._sink, self.schema, options=IPC_OPTIONS)
        self.rows = 0
        self._closed = False

    def write_keyframe(self, rows: Sequence[dict]) -> None:
        """Append the camera rows of one keyframe (dicts keyed by column name, see :func:`rows_to_batch`); a
        non-finite float (ray, pose, intrinsics, scale) is a DataError naming the shard and camera."""
        for r in rows:
            for name in FLOAT_COLUMNS:
                if not np.isfinite(np.asarray(r[name], np.float64)).all():
                    raise DataError(f"{self.path}: sample {r['sample_token']} {r['camera']}: non-finite {name}; "
                                    "nothing written for this scene")
        self._writer.write_batch(rows_to_batch(rows, self.schema))
        self.rows += len(rows)

    def close(self) -> dict:
        """Finish, fsync, move into place; returns {rows, bytes, sha256, xxh3_128}."""
        self._writer.close()
        self._sink.flush()
        os.fsync(self._sink.fileno())
        self._sink.close()
        os.replace(self.tmp, self.path)
        self._closed = True
        return {"rows": self.rows, **file_checksums(self.path)}

    def abort(self) -> None:
        if not self._closed:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - already failing; the temp file is removed below
                pass
            self._sink.close()
            self.tmp.unlink(missing_ok=True)
            self._closed = True

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


FLOAT_COLUMNS = ("K", "T_world_ego", "T_ego_cam", "T_world_ego_lidar", "ray_uv", "ray_depth", "feat_scales")
"""Float columns of a shard row; every value is finite."""


def rows_to_batch(rows: Sequence[dict], schema: pa.Schema) -> pa.RecordBatch:
    """Record batch of camera rows. Matrices may be numpy arrays (flattened row-major), lists as numpy arrays."""
    cols = []
    for f in schema:
        vals = [r[f.name] for r in rows]
        t = f.type
        if pa.types.is_fixed_size_list(t):
            flat = np.stack([np.asarray(v, np.float64).reshape(-1) for v in vals])
            cols.append(pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), t.value_type), t.list_size))
        elif pa.types.is_list(t):
            arrs = [np.asarray(v).reshape(-1) for v in vals]
            offsets = np.concatenate([[0], np.cumsum([len(a) for a in arrs])]).astype(np.int32)
            values = np.concatenate(arrs) if arrs else np.zeros(0)
            cols.append(pa.ListArray.from_arrays(pa.array(offsets, pa.int32()),
                                                 pa.array(values.astype(t.value_type.to_pandas_dtype()),
                                                          t.value_type)))
        else:
            cols.append(pa.array(vals, t))
    return pa.RecordBatch.from_arrays(cols, schema=schema)


def write_text_table(path: Path, prompts: Sequence[str], class_names: Sequence[str], occ3d: Sequence[int],
                     embeddings: np.ndarray, teacher_id: str, reducer_id: Optional[str], vocabulary_hash: str) -> dict:
    """Write the vocabulary text embeddings (P, L) as an Arrow IPC file; returns {file, rows, bytes, sha256,
    xxh3_128}."""
    P, L = embeddings.shape
    meta = {b"langocc.schema": SCHEMA_NAME.encode() + b".text", b"langocc.schema_version": str(SCHEMA_VERSION).encode(),
            b"langocc.teacher_id": teacher_id.encode(), b"langocc.feature_dim": str(L).encode(),
            b"langocc.reducer_id": (reducer_id or "").encode(), b"langocc.vocabulary_hash": vocabulary_hash.encode()}
    schema = text_schema(L, meta)
    table = pa.table({
        "prompt": pa.array(list(prompts), pa.string()), "class_name": pa.array(list(class_names), pa.string()),
        "occ3d_index": pa.array(list(occ3d), pa.int16()),
        "embedding": pa.FixedSizeListArray.from_arrays(pa.array(embeddings.astype(np.float32).reshape(-1)), L),
    }, schema=schema)
    tmp = tmp_name(path)
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, schema, options=IPC_OPTIONS) as w:
        w.write_table(table)
    os.replace(tmp, path)
    return {"file": path.name, "rows": P, **file_checksums(path)}


def write_manifest(cache_dir: Path, cache_config: dict, scene_records: Sequence[dict], text_record: dict) -> Path:
    """Write manifest.json (last step of an extraction). ``scene_records``: the scenes' sidecars, in scene order."""
    manifest = {
        "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "teacher": cache_config["teacher"],
        "feature_dim": cache_config["feature_dim"],
        "reducer_id": cache_config.get("reducer_id"),
        "reducer": cache_config.get("reducer"),
        "image_size": cache_config["image_size"],
        "feature_encoding": FEATURE_ENCODING,
        "vocabulary_hash": cache_config["vocabulary_hash"],
        "extraction": cache_config["extraction"],
        "text_embeddings": text_record,
        "shards": [{k: v for k, v in s.items() if k != "checksum"} for s in scene_records],
        "n_rows": int(sum(s["rows"] for s in scene_records)),
        "n_keyframes": int(sum(s["n_keyframes"] for s in scene_records)),
        "bytes": int(sum(s["bytes"] for s in scene_records)),
    }
    path = Path(cache_dir) / MANIFEST
    write_json_atomic(path, with_checksum(manifest))
    return path


def shard_path(cache_dir: Path, scene_name: str) -> Path:
    return Path(cache_dir) / SHARD_DIR / f"{scene_name}.arrow"


def sidecar_path(cache_dir: Path, scene_name: str) -> Path:
    """``progress/<scene>.json``: written after the scene's shard is in place (rows, bytes, sha256)."""
    return Path(cache_dir) / PROGRESS_DIR / f"{scene_name}.json"
