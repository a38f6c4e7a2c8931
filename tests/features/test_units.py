"""Vocabulary data, int8 map encoding and bilinear sampling, LiDAR ray projection (pure functions)."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from langocc.geometry import make_transform
from langocc.pipeline.feature_cache.encoding import dequantize_int8, quantize_int8, sample_int8_map, sample_map
from langocc.pipeline.feature_cache.rays import lidar_rays
from langocc.vocabulary import OCC3D_CLASS_NAMES, load_templates, load_vocabulary


def test_vocabulary_is_the_papers_table():
    v = load_vocabulary()
    assert len(v.classes) == 17 and len(v.prompts) == 76
    assert [c.name for c in v.classes][-1] == "background"
    for c in v.classes:
        if c.name != "background":
            assert OCC3D_CLASS_NAMES[c.occ3d_index] == c.name
    assert v.class_by_name("background").occ3d_index == 0 and "sky" in v.class_by_name("background").prompts
    assert v.class_by_name("sidewalk").prompts == ("sidewalk", "pedestrian walkway", "bike path")
    assert len(v.class_by_name("manmade").prompts) == 15
    assert v.content_hash() == load_vocabulary().content_hash()
    assert len(load_templates("clip")) == 85 and all(t.count("{}") == 1 for t in load_templates("clip"))


def test_int8_map_round_trip():
    rng = np.random.default_rng(0)
    fmap = rng.normal(size=(5, 7, 384)).astype(np.float32)
    fmap /= np.linalg.norm(fmap, axis=-1, keepdims=True)
    codes, scales = quantize_int8(fmap)
    assert codes.dtype == np.int8 and scales.shape == (5, 7)
    back = dequantize_int8(codes, scales)
    cos = (back * fmap).sum(-1) / np.linalg.norm(back, axis=-1)
    assert cos.min() > 0.9999


def test_sampling_equals_torch_bilinear_upsampling():
    """features_at(pixel) == F.interpolate(map, (H, W), bilinear, align_corners=False) at that pixel."""
    rng = np.random.default_rng(1)
    fmap = rng.normal(size=(4, 6, 8)).astype(np.float32)
    H, W = 20, 36
    up = F.interpolate(torch.from_numpy(fmap).permute(2, 0, 1)[None], size=(H, W), mode="bilinear",
                       align_corners=False)[0].permute(1, 2, 0).numpy()
    vv, uu = np.mgrid[0:H, 0:W]
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)
    got = sample_map(fmap, uv, (H, W), normalize=False)
    assert np.allclose(got, up.reshape(-1, 8), atol=1e-5)
    codes, scales = quantize_int8(fmap)
    a = sample_int8_map(codes, scales, uv, (H, W))
    b = sample_map(dequantize_int8(codes, scales), uv, (H, W))
    assert np.allclose(a, b, atol=1e-5)


def test_lidar_rays_chain_and_filters():
    K = np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]])
    T_ego_cam = make_transform([1.0, 0, 1.5], [0.5, -0.5, 0.5, -0.5])  # camera looks along ego +x
    T_world_ego_cam = make_transform([10.0, 0, 0], [1, 0, 0, 0])
    T_world_ego_lidar = make_transform([9.0, 0, 0], [1, 0, 0, 0])  # ego moved 1 m between lidar and camera
    T_ego_lidar = make_transform([0, 0, 1.8], [1, 0, 0, 0])
    pts = np.array([[12.0, 0.0, -0.3], [2.5, 0.0, -0.3], [-10.0, 0, 0], [12.0, 40.0, 0.0]])  # ahead, near, behind, side
    uv, depth, idx = lidar_rays(pts, T_world_ego_lidar, T_ego_lidar, T_world_ego_cam, T_ego_cam, K, (60, 80))
    # point 0: world x = 9 + 12 = 21 -> ego(t_cam) x = 11 -> camera z = 10, straight ahead at the camera height
    assert idx.tolist() == [0] and np.isclose(depth[0], 10.0)
    assert np.allclose(uv[0], [39.5, 29.5], atol=1e-6)
    # point 1 is 0.5 m in front of the camera: dropped by min_depth = 1 m, kept with 0.1
    _, _, idx2 = lidar_rays(pts, T_world_ego_lidar, T_ego_lidar, T_world_ego_cam, T_ego_cam, K, (60, 80), min_depth=0.1)
    assert idx2.tolist() == [0, 1]
