"""Consensus teacher maps: the sliding-window voxel means against a brute-force computation, cells and their means,
and the cached-scene glue against the fake scenes' known world points."""
from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from langocc.consensus import cell_index, cell_means, voxel_ids, window_consensus
from langocc.geometry import invert_transform, transform_points
from langocc.pipeline.train.batch import teacher_maps

from fake_cache import make_scene
from fixtures.benchmarks import benchmark_module

with benchmark_module("consensus_targets") as _mod:
    scene_consensus_maps = _mod.scene_consensus_maps


def unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def test_voxel_ids_group_points_of_one_voxel_and_floor_negative_coordinates():
    pts = np.array([[0.1, 0.1, 0.1], [0.4, 0.2, 0.3], [-0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [-0.4, 0.4, 0.0]])
    ids, n = voxel_ids(pts, 0.5)
    assert n == 3
    assert ids[0] == ids[1] and ids[2] == ids[4]
    assert len({ids[0], ids[2], ids[3]}) == 3
    with pytest.raises(ValueError, match="voxel"):
        voxel_ids(pts, 0.0)


@pytest.mark.parametrize("horizon", [0, 1, 3, 10])
def test_window_consensus_is_the_normalised_sum_over_the_window_at_each_voxel(horizon):
    rng = np.random.default_rng(horizon)
    T, V, L = 7, 12, 5
    ids = [rng.integers(0, V, size=int(rng.integers(0, 30))) for _ in range(T)]
    feats = [rng.normal(size=(len(i), L)) for i in ids]
    got = window_consensus(ids, feats, V, horizon)
    for t in range(T):
        sums = defaultdict(lambda: np.zeros(L))
        for k in range(max(0, t - horizon), min(T - 1, t + horizon) + 1):
            for v, f in zip(ids[k], feats[k]):
                sums[int(v)] += f
        want = np.array([sums[int(v)] / np.linalg.norm(sums[int(v)]) for v in ids[t]]).reshape(-1, L)
        np.testing.assert_allclose(got[t], want, atol=1e-5)


def test_window_consensus_refuses_ids_outside_the_voxels():
    with pytest.raises(ValueError, match="voxel ids"):
        window_consensus([np.array([0, 3])], [np.ones((2, 4))], 3, 1)


def test_cells_of_pixels_and_their_normalised_means():
    cells = cell_index(np.array([[0.0, 0.0], [223.9, 127.9], [4.5, 0.0], [-3.0, 500.0]]), (128, 224), (28, 50))
    assert cells.tolist() == [0, 27 * 50 + 49, 1, 27 * 50]
    means, counts = cell_means(np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 3.0]]), np.array([2, 2, 0]), 4)
    assert counts.tolist() == [1, 0, 2, 0]
    np.testing.assert_allclose(means, [[0, 1], [0, 0], [2 ** -0.5, 2 ** -0.5], [0, 0]], atol=1e-6)


def test_scene_consensus_maps_replace_the_lidar_cells_with_the_window_mean_of_their_voxels():
    """Expected maps computed from the fake scene's own world points (not from ``ray_uv`` and ``ray_depth``):
    each replaced cell is the normalised mean, over its rays, of the normalised sum of every window ray's
    feature in that ray's voxel; every other cell keeps the teacher."""
    scene = make_scene("s", n_keyframes=4, image_hw=(48, 80), n_points=1500, seed=3)
    kfs, voxel, H = scene.keyframes, 2.0, 1
    maps, stats = scene_consensus_maps(kfs, H, voxel)
    T_ref_world = invert_transform(kfs[0].T_world_ego_lidar)
    keys = [[np.floor(transform_points(T_ref_world, cam.ray_world) / voxel).astype(np.int64) for cam in kf.cameras]
            for kf in kfs]
    feats = [[cam.features_at(cam.ray_uv) for cam in kf.cameras] for kf in kfs]
    agree = checked = 0
    for t, kf in enumerate(kfs):
        sums = defaultdict(lambda: 0.0)
        for k in range(max(0, t - H), min(len(kfs) - 1, t + H) + 1):
            for key_c, f_c in zip(keys[k], feats[k]):
                for key, f in zip(map(tuple, key_c), f_c):
                    sums[key] = sums[key] + f
        own = teacher_maps(kf).astype(np.float32)
        got = maps[t].astype(np.float32)
        for c, cam in enumerate(kf.cameras):
            h, w = own.shape[1:3]
            cells = cell_index(cam.ray_uv, cam.image.shape[:2], (h, w))
            want = defaultdict(lambda: 0.0)
            for cell, key in zip(cells, map(tuple, keys[t][c])):
                want[int(cell)] = want[int(cell)] + unit(sums[key])
            flat_got, flat_own = got[c].reshape(h * w, -1), own[c].reshape(h * w, -1)
            untouched = np.setdiff1d(np.arange(h * w), cells)
            np.testing.assert_array_equal(flat_got[untouched], flat_own[untouched])
            for cell, v in want.items():
                checked += 1
                agree += bool(np.allclose(flat_got[cell], unit(v), atol=2e-3))  # float16 maps
    assert checked > 500
    assert agree >= 0.99 * checked  # a return within float error of a voxel face may fall on the other side
    assert stats.cells == checked and 0 < stats.coverage < 1


def test_scene_consensus_maps_pool_in_the_reduced_space():
    """With ``reduce`` the maps are the reduced teacher maps, and a replaced cell is a mean of reduced features."""
    scene = make_scene("s", n_keyframes=2, image_hw=(48, 80), n_points=400, seed=5)
    P = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    reduce = lambda f: unit(f @ P)  # noqa: E731
    maps, stats = scene_consensus_maps(scene.keyframes, 1, 1.0, reduce)
    own = teacher_maps(scene.keyframes[0], reduce).astype(np.float32)
    assert maps[0].shape == own.shape and own.shape[-1] == 3
    changed = np.abs(maps[0].astype(np.float32) - own).sum(-1) > 1e-6
    assert 0 < changed.sum() == stats.cells - int((np.abs(maps[1].astype(np.float32) - teacher_maps(
        scene.keyframes[1], reduce).astype(np.float32)).sum(-1) > 1e-6).sum())
    np.testing.assert_allclose(np.linalg.norm(maps[0].astype(np.float32)[changed], axis=-1), 1.0, atol=2e-3)
