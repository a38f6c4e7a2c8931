"""The feature cache written from the tiny world's MCAPs: contents, dtypes, order, manifest, foreign readers."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as ds
import pytest
from fixtures.cache import TINY_CACHE_IMAGE_SIZE

from langocc.geometry import invert_transform, scale_intrinsics
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.feature_cache.encoding import sample_map
from langocc.pipeline.feature_cache.io import sha256_file
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.records import CAMERA_NAMES
from langocc.pipeline.teachers.base import TeacherView


@pytest.fixture(scope="module")
def cache(tiny_cache_dir):
    return FeatureCache(tiny_cache_dir, verify=True)


def test_meta_and_manifest(cache, tiny_cache_dir, tiny_mcap_dir):
    m = cache.meta
    assert m.teacher_id.startswith("oracle:") and m.feature_dim == 384 and m.teacher_dim == 384
    assert m.reducer_id is None and m.schema_version == 1 and m.image_size == TINY_CACHE_IMAGE_SIZE
    scenes = cache.scenes()
    names = [Path(p).stem for p in list_scenes(str(tiny_mcap_dir))]
    assert [s.scene_name for s in scenes] == names
    n_kf = sum(s.n_keyframes for s in scenes)
    assert m.n_rows == n_kf * len(CAMERA_NAMES)
    manifest = json.loads((Path(tiny_cache_dir) / "manifest.json").read_text())
    for shard in manifest["shards"]:
        path = Path(tiny_cache_dir) / shard["file"]
        assert sha256_file(path) == shard["sha256"] and path.stat().st_size == shard["bytes"]
    assert not list(Path(tiny_cache_dir).rglob("*.tmp-*"))


def test_text_embeddings(cache):
    te = cache.text_embeddings()
    assert len(te.prompts) == 76 and te.embeddings.shape == (76, 384) and te.embeddings.dtype == np.float32
    assert np.allclose(np.linalg.norm(te.embeddings, axis=1), 1, atol=1e-5)
    assert te.class_names.count("background") == 2 and "sky" in te.prompts
    assert te.occ3d_indices[te.prompts.index("sidewalk")] == 13


def test_rows_match_the_mcap(cache, tiny_mcap_dir, oracle_teacher):
    """Every camera row equals what the MCAP holds: order, tokens, poses, K scaled, image resized, rays, features."""
    H, W = TINY_CACHE_IMAGE_SIZE
    worst_cos = 1.0
    for path, scene in zip(list_scenes(str(tiny_mcap_dir)), cache.iter_scenes()):
        with open_scene(path) as src:
            oracle_teacher.begin_scene(src.info)
            assert (scene.scene_name, scene.scene_token, scene.split) == (src.info.scene_name, src.info.scene_token,
                                                                          src.info.split)
            kfs = list(src.keyframes())
            assert [k.sample_token for k in scene.keyframes] == [k.sample_token for k in kfs]
            for kf_src, kf in zip(kfs, scene.keyframes):
                assert kf.index == kf_src.index and kf.timestamp_us == kf_src.timestamp_us
                assert np.array_equal(kf.T_world_ego_lidar, kf_src.lidar.T_world_ego)
                assert kf.gt_ref.mcap_file == Path(path).name and kf.gt_ref.sample_token == kf.sample_token
                assert [c.name for c in kf.cameras] == list(CAMERA_NAMES)
                for j, cam in enumerate(kf.cameras):
                    c = kf_src.cameras[cam.name]
                    assert cam.cam_index == j and cam.timestamp_us == c.timestamp_us
                    assert np.array_equal(cam.T_world_ego, c.T_world_ego) and np.array_equal(cam.T_ego_cam,
                                                                                             c.T_ego_cam)
                    assert np.allclose(cam.K, scale_intrinsics(c.K, W / c.width, H / c.height))
                    img = cam.image
                    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
                    full = cv2.cvtColor(cv2.imdecode(np.frombuffer(c.jpeg, np.uint8), cv2.IMREAD_COLOR),
                                        cv2.COLOR_BGR2RGB)
                    small = cv2.resize(full, (W, H), interpolation=cv2.INTER_AREA)
                    assert np.abs(img.astype(int) - small).mean() < 4  # JPEG re-encode only
                    assert cam.ray_uv.dtype == np.float32 and cam.ray_uv.shape == (len(cam.ray_depth), 2)
                    assert cam.ray_depth.dtype == np.float32 and (cam.ray_depth > 1.0).all()
                    assert len(cam.ray_uv) > 50
                    # rays: independent projection of the LiDAR points through the chain of the design doc
                    pts = kf_src.lidar.points[cam.ray_point_index, :3].astype(np.float64)
                    T_cam_lidar = (invert_transform(c.T_ego_cam) @ invert_transform(c.T_world_ego)
                                   @ kf_src.lidar.T_world_ego @ kf_src.lidar.T_ego_lidar)
                    p = pts @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
                    uvw = p @ cam.K.T
                    assert np.allclose(uvw[:, :2] / uvw[:, 2:], cam.ray_uv, atol=1e-3)
                    assert np.allclose(p[:, 2], cam.ray_depth, rtol=1e-5)
                    # features: stored vs the exact teacher map at the ray pixels
                    ids = cv2.imdecode(np.frombuffer(c.instance_png, np.uint8), cv2.IMREAD_UNCHANGED)
                    exact = oracle_teacher.encode_images([TeacherView(
                        full, f"{scene.scene_name}/{kf.sample_token}/{cam.name}", instance_ids=ids)])[0]
                    assert cam.map_size == exact.shape[:2]
                    stored = cam.ray_features
                    assert stored.dtype == np.float32 and stored.shape == (len(cam.ray_uv), 384)
                    cos = (stored * sample_map(exact, cam.ray_uv, (H, W))).sum(1)
                    worst_cos = min(worst_cos, float(cos.min()))
                    assert np.allclose(cam.feature_map(), exact, atol=0.01)
    assert worst_cos > 0.999


def test_readable_without_our_code(tiny_cache_dir, cache):
    """pyarrow.dataset reads the shards; DuckDB queries them (through the Arrow dataset) without langocc."""
    dataset = ds.dataset(str(Path(tiny_cache_dir) / "shards"), format="arrow")
    table = dataset.to_table(columns=["scene_name", "keyframe_index", "cam_index", "ray_depth"])
    assert table.num_rows == cache.meta.n_rows
    duckdb = pytest.importorskip("duckdb")
    con = duckdb.connect()
    con.register("cache", dataset)
    rows = con.execute("SELECT scene_name, count(*) AS n, min(cam_index), max(cam_index), "
                       "sum(len(ray_depth)) FROM cache GROUP BY scene_name ORDER BY scene_name").fetchall()
    assert [r[0] for r in rows] == sorted(s.scene_name for s in cache.scenes())
    assert all(r[2] == 0 and r[3] == 5 for r in rows)
    assert sum(r[1] for r in rows) == cache.meta.n_rows
