"""On the real tiny cache: rays built by the trainer for the current AND adjacent keyframes, followed to their
LiDAR distance, end in voxels that the Occ3D ground truth (read from the MCAPs) marks occupied."""
import numpy as np

from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import draw_rays
from langocc.pipeline.train.geometry import _gt_by_token
from langocc.pipeline.train.stream import temporal_windows


def test_lidar_ray_endpoints_land_in_occupied_gt_voxels(tiny_cache_dir, tiny_mcap_dir):
    cache = FeatureCache(tiny_cache_dir)
    entry = cache.scenes()[0]
    scene = cache.load_scene(entry)
    H = 1
    t = 1 if len(scene.keyframes) > 2 else 0
    frames = dict(temporal_windows(scene.keyframes, H))[t]
    kf = frames[H]
    occupied, _ = _gt_by_token(tiny_mcap_dir, [entry.scene_name])[kf.sample_token]
    rays = draw_rays(frames, kf, H, 3000, "lidar", np.random.default_rng(0))
    end = rays["origins"] + rays["directions"] * rays["ray_distance"][:, None]
    idx = np.floor((end - np.array([-40.0, -40.0, -1.0])) / 0.4).astype(int)
    inside = ((idx >= 0) & (idx < [200, 200, 16])).all(axis=1)
    near_occ = np.zeros(len(idx), bool)  # occupied within one voxel (LiDAR hits lie on voxel faces)
    for d in np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1]), -1).reshape(-1, 3):
        j = np.clip(idx + d, 0, [199, 199, 15])
        near_occ |= occupied[j[:, 0], j[:, 1], j[:, 2]]
    for off in (-1, 0, 1):
        sel = inside & (rays["ray_offset"] == off)
        if frames[off + H] is kf and off != 0:
            continue  # clamped at the scene end: the same frame as the centre
        assert sel.sum() > 50, f"too few in-grid rays from offset {off}"
        assert near_occ[sel].mean() > 0.9, f"offset {off}: {near_occ[sel].mean():.3f} of ray ends near occupied voxels"


def test_lidar_carving_labels_agree_with_the_occ3d_gt(tiny_cache_dir, tiny_mcap_dir):
    """Occupied carving labels (model grid) sit on GT-occupied Occ3D voxels, free ones on GT-free voxels."""
    from langocc.pipeline.train.batch import lidar_carving_target

    cache = FeatureCache(tiny_cache_dir)
    entry = cache.scenes()[0]
    frames = dict(temporal_windows(cache.load_scene(entry).keyframes, 1))[0]
    kf = frames[1]
    occupied, mask = _gt_by_token(tiny_mcap_dir, [entry.scene_name])[kf.sample_token]
    from langocc.config import GridConfig

    grid = GridConfig((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (100, 100, 16))  # 0.8 m cells: 2x2x1 Occ3D voxels
    lab = lidar_carving_target(frames, kf, grid, step=0.4, margin=0.4, carve_rays=4096,
                               rng=np.random.default_rng(0))
    gt = occupied.reshape(100, 2, 100, 2, 16).any(axis=(1, 3))
    seen = mask.reshape(100, 2, 100, 2, 16).any(axis=(1, 3))
    occ, free = (lab == 1) & seen, (lab == 0) & seen
    assert occ.sum() > 200 and free.sum() > 1000
    assert gt[occ].mean() > 0.9, f"{gt[occ].mean():.3f} of occupied labels on GT-occupied cells"
    assert gt[free].mean() < 0.1, f"{gt[free].mean():.3f} of free labels on GT-occupied cells"
