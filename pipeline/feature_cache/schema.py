"""The Arrow layout of the feature cache, built from ``schemas/feature_cache.v1.json`` (writer and reader share it)."""
from __future__ import annotations

import re
from functools import lru_cache

import pyarrow as pa

from langocc.errors import SchemaMismatchError
from langocc.schemas import load_schema

SCHEMA_NAME = "feature_cache"
SCHEMA_VERSION = 1
SHARD_DIR = "shards"
PROGRESS_DIR = "progress"
MANIFEST = "manifest.json"
CACHE_CONFIG = "cache_config.json"
TEXT_FILE = "text_embeddings.arrow"
SCHEMA_FILE = "SCHEMA.json"
"""The versioned schema document, copied into every cache folder (what a reader without langocc decodes with)."""
FEATURE_ENCODING = "int8_map"
IPC_OPTIONS = pa.ipc.IpcWriteOptions(compression="zstd")

_SCALARS = {
    "string": pa.string(), "binary": pa.binary(), "int8": pa.int8(), "int16": pa.int16(), "int32": pa.int32(),
    "int64": pa.int64(), "float32": pa.float32(), "float64": pa.float64(),
}


def arrow_type(spec: str, **params: int) -> pa.DataType:
    """Arrow type of a schema type string: ``int32``, ``list<float32>``, ``fixed_size_list<float64>[9]``."""
    m = re.fullmatch(r"(fixed_size_list|list)<(\w+)>(?:\[(\w+)\])?", spec)
    if m is None:
        return _SCALARS[spec]
    kind, inner, size = m.groups()
    if kind == "list":
        return pa.list_(_SCALARS[inner])
    n = int(size) if size.isdigit() else int(params[size])
    return pa.list_(_SCALARS[inner], n)


@lru_cache(maxsize=None)
def _spec() -> dict:
    spec = load_schema(f"{SCHEMA_NAME}.v{SCHEMA_VERSION}")
    assert spec["version"] == SCHEMA_VERSION
    return spec


def schema_document() -> dict:
    """``schemas/feature_cache.v<N>.json`` as a dict (columns, units, the int8 dequantisation formula)."""
    return _spec()


FIELD_METADATA_KEYS = ("doc", "unit", "shape", "decode", "formula")
"""Keys of a column's schema entry stored as that Arrow field's metadata."""


def _field(col: dict, **params: int) -> pa.Field:
    meta = {k.encode(): str(col[k]).encode() for k in FIELD_METADATA_KEYS if k in col}
    return pa.field(col["name"], arrow_type(col["type"], **params), nullable=False, metadata=meta or None)


def shard_metadata(teacher_id: str, feature_dim: int, reducer_id: str | None) -> dict[bytes, bytes]:
    """Schema metadata stored in every shard (lets a reader reject shards of another version)."""
    return {
        b"langocc.schema": SCHEMA_NAME.encode(),
        b"langocc.schema_version": str(SCHEMA_VERSION).encode(),
        b"langocc.teacher_id": teacher_id.encode(),
        b"langocc.feature_dim": str(int(feature_dim)).encode(),
        b"langocc.reducer_id": (reducer_id or "").encode(),
        b"langocc.feature_encoding": FEATURE_ENCODING.encode(),
    }


def row_schema(metadata: dict[bytes, bytes] | None = None) -> pa.Schema:
    """Arrow schema of a shard row (column order = the JSON file's); each field carries its doc, unit and shape
    (and the decoding formula) as field metadata."""
    return pa.schema([_field(c) for c in _spec()["columns"]], metadata=metadata)


def text_schema(feature_dim: int, metadata: dict[bytes, bytes] | None = None) -> pa.Schema:
    """Arrow schema of the text-embedding table."""
    cols = _spec()["text_embeddings"]["columns"]
    return pa.schema([_field(c, feature_dim=feature_dim) for c in cols], metadata=metadata)


def check_shard_schema(schema: pa.Schema, path) -> dict[str, str]:
    """Decoded langocc metadata of a shard; SchemaMismatchError if it is not a v1 feature-cache shard."""
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    if meta.get("langocc.schema") != SCHEMA_NAME:
        raise SchemaMismatchError(f"{path}: not a langocc feature-cache shard (schema {meta.get('langocc.schema')!r})")
    if meta.get("langocc.schema_version") != str(SCHEMA_VERSION):
        raise SchemaMismatchError(f"{path}: feature-cache schema version {meta.get('langocc.schema_version')}, "
                                  f"this reader reads version {SCHEMA_VERSION}; re-extract the cache")
    expected = row_schema()
    if not schema.remove_metadata().equals(expected):
        raise SchemaMismatchError(f"{path}: columns differ from feature_cache.v{SCHEMA_VERSION}.json")
    return meta
