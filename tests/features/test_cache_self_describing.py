"""The cache describes itself: SCHEMA.json in the folder and Arrow field metadata in every shard are enough for
pyarrow / DuckDB alone to decode a feature map, equal to what the langocc reader returns."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa

from langocc.pipeline.feature_cache import FeatureCache
from langocc.schemas import load_schema

# Runs in a fresh interpreter that never imports langocc: the decoding recipe is read from the cache itself.
DECODE_WITHOUT_LANGOCC = r"""
import json, sys
import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds

cache, out = sys.argv[1], sys.argv[2]
manifest = json.load(open(f"{cache}/manifest.json"))
schema_doc = json.load(open(f"{cache}/SCHEMA.json"))
shard = f"{cache}/{manifest['shards'][0]['file']}"
with pa.memory_map(shard) as src:
    table = pa.ipc.open_file(src).read_all()
feature_dim = int(table.schema.metadata[b"langocc.feature_dim"])
row = table.slice(0, 1).to_pylist()[0]
# 1. pyarrow: the formula stored as the feat_codes field's metadata, evaluated on the row's columns
decode = table.schema.field("feat_codes").metadata[b"decode"].decode()
fmap = eval(decode, {"np": np}, {**row, "feature_dim": feature_dim})
# 2. DuckDB over the Arrow dataset, with the formula from SCHEMA.json
import duckdb
shards = ds.dataset(f"{cache}/shards", format="arrow")
con = duckdb.connect()
con.register("shards", shards)
h, w, codes, scales = con.execute(
    "SELECT feat_h, feat_w, feat_codes, feat_scales FROM shards WHERE sample_data_token = ?",
    [row["sample_data_token"]]).fetchone()
formula = schema_doc["feature_encodings"]["int8_map"]["numpy"]
fmap_duckdb = eval(formula, {"np": np}, {"feat_codes": codes, "feat_scales": scales, "feat_h": h, "feat_w": w,
                                         "feature_dim": feature_dim})
np.savez(out, fmap=fmap, fmap_duckdb=fmap_duckdb, token=row["sample_data_token"],
         units=json.dumps({f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in table.schema}))
assert not [m for m in sys.modules if m.split(".")[0] == "langocc"], "imported langocc"
"""


def test_a_feature_map_decodes_from_the_cache_alone(tiny_cache_dir, tmp_path):
    out = tmp_path / "decoded.npz"
    subprocess.run([sys.executable, "-c", DECODE_WITHOUT_LANGOCC, tiny_cache_dir, str(out)], check=True,
                   cwd=tmp_path)
    got = np.load(out)
    cache = FeatureCache(tiny_cache_dir)
    cam = cache.load_scene(cache.scenes()[0]).keyframes[0].cameras[0]
    assert str(got["token"]) == cam.sample_data_token
    assert got["fmap"].dtype == np.float32 and np.array_equal(got["fmap"], cam.feature_map())
    assert np.array_equal(got["fmap_duckdb"], cam.feature_map())
    units = json.loads(str(got["units"]))
    assert units["ray_depth"] == "m" and units["ray_uv"] == "px" and units["cam_timestamp_us"] == "us"


def test_schema_file_and_field_metadata_are_the_versioned_schema(tiny_cache_dir):
    spec = load_schema("feature_cache.v1")
    assert json.loads((Path(tiny_cache_dir) / "SCHEMA.json").read_text()) == spec
    manifest = json.loads((Path(tiny_cache_dir) / "manifest.json").read_text())
    with pa.memory_map(str(Path(tiny_cache_dir) / manifest["shards"][0]["file"])) as src:
        schema = pa.ipc.open_file(src).schema
    for col in spec["columns"]:
        meta = {k.decode(): v.decode() for k, v in (schema.field(col["name"]).metadata or {}).items()}
        assert meta == {k: col[k] for k in ("doc", "unit", "shape", "decode", "formula") if k in col}, col["name"]
    assert "127" in spec["feature_encodings"]["int8_map"]["formula"]
    with pa.memory_map(str(Path(tiny_cache_dir) / "text_embeddings.arrow")) as src:
        text = pa.ipc.open_file(src).schema
    assert text.field("embedding").metadata[b"shape"] == b"(feature_dim,)"
