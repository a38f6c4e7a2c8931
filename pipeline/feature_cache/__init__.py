"""The feature cache: Arrow IPC (zstd) shards of everything training needs, written by ``langocc extract-features``.

Layout (``schemas/feature_cache.v1.json``)::

    CACHE_DIR/SCHEMA.json                the versioned schema (columns, units, the int8 dequantisation formula)
    CACHE_DIR/manifest.json              written last: teacher, L, reducer, image size, shards (rows, bytes,
                                         sha256, xxh3_128), a checksum of its own content
    CACHE_DIR/cache_config.json          the extraction settings (a rerun must match them to resume)
    CACHE_DIR/text_embeddings.arrow      vocabulary prompt embeddings (P, L), tagged with teacher id and L
    CACHE_DIR/shards/<scene>.arrow       one row per (keyframe, camera), one record batch per keyframe
    CACHE_DIR/progress/<scene>.json      sidecar: the shard is complete (rows, bytes, sha256, xxh3_128)

Reader API (docs/design.md)::

    cache = FeatureCache(cache_dir)      # CacheMeta in cache.meta; DataError / SchemaMismatchError if invalid;
                                         # each file is checked against its xxh3_128 when first opened
    cache.text_embeddings()              # TextEmbeddings(prompts, class_names, embeddings (P, L), occ3d_indices)
    cache.scenes()                       # [SceneEntry(scene_name, scene_token, split, n_keyframes, shard)]
    for scene in cache.iter_scenes(split="train"):
        kf = scene.keyframes[i]          # CachedKeyframe(sample_token, index, timestamp_us, T_world_ego_lidar,
                                         #                cameras, gt_ref)
        cam = kf.cameras[j]              # CachedCamera: image, K, T_world_ego, T_ego_cam, ray_uv, ray_depth,
                                         #   ray_point_index, ray_features, features_at(uv), feature_map()

The shards are plain Arrow: ``pyarrow.dataset.dataset(CACHE_DIR / "shards", format="arrow")`` reads them, and DuckDB
queries that dataset directly; each field's metadata holds its doc, unit and shape (``feat_codes``: the decoding).
"""
from langocc.pipeline.feature_cache.reader import (
    CacheMeta, CachedCamera, CachedKeyframe, CachedScene, FeatureCache, GTRef, SceneEntry, TextEmbeddings,
    read_shard,
)
from langocc.pipeline.feature_cache.schema import SCHEMA_VERSION

__all__ = ["FeatureCache", "CacheMeta", "TextEmbeddings", "SceneEntry", "CachedScene", "CachedKeyframe",
           "CachedCamera", "GTRef", "read_shard", "SCHEMA_VERSION"]
