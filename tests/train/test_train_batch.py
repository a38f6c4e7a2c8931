"""Training samples: rays cast at LiDAR-projected pixels land on the LiDAR points (current and adjacent frames),
targets follow their rays, the window's frames are all used, grid rays sample the feature map."""
import numpy as np
import pytest
from fake_cache import make_scene

from langocc.config import GridConfig
from langocc.errors import DataError
from langocc.geometry import invert_transform, transform_points
from langocc.pipeline.formats.model_input import model_inputs
from langocc.pipeline.train.batch import build_sample, collate, draw_rays, lidar_carving_target, window_lidar
from langocc.pipeline.train.stream import SampleKey, temporal_windows


def _windows(scene, H):
    return dict(temporal_windows(scene.keyframes, H))


def _world_point_of_ray(frames, rays):
    return np.array([frames[s].cameras[c].ray_world[i]
                     for s, c, i in zip(rays["ray_slot"], rays["ray_cam"], rays["ray_index"])])


@pytest.mark.parametrize("H", [0, 2])
def test_lidar_rays_land_on_the_lidar_points_in_ego_t0(H):
    scene = make_scene("geo", n_keyframes=6, seed=1)
    t0 = 2
    frames = _windows(scene, H)[t0]
    center = frames[H]
    rays = draw_rays(frames, center, H, 400, "lidar", np.random.default_rng(0))
    pts = rays["origins"] + rays["directions"] * rays["ray_distance"][:, None]
    world = _world_point_of_ray(frames, rays)
    expected = transform_points(invert_transform(center.T_world_ego_lidar), world)
    np.testing.assert_allclose(pts, expected, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(rays["directions"], axis=1), 1.0, atol=1e-5)
    # each target is the teacher feature of the camera pixel the ray went through
    for r in range(0, 400, 37):
        cam = frames[rays["ray_slot"][r]].cameras[rays["ray_cam"][r]]
        np.testing.assert_allclose(rays["targets"][r], cam.ray_features[rays["ray_index"][r]], atol=2e-3)
    if H:
        assert {-2, -1, 1, 2} <= set(rays["ray_offset"].tolist())  # adjacent frames really are used
        assert np.abs(pts[rays["ray_offset"] != 0] - expected[rays["ray_offset"] != 0]).max() < 2e-3
    else:
        assert set(rays["ray_offset"].tolist()) == {0}


def test_rays_inside_grid_keep_only_lidar_points_inside_the_bounds_and_the_far_plane():
    scene = make_scene("inside", n_keyframes=4, seed=4)
    H = 1
    frames = _windows(scene, H)[1]
    center = frames[H]
    every = draw_rays(frames, center, H, 4000, "lidar", np.random.default_rng(0))
    end = every["origins"] + every["directions"] * every["ray_distance"][:, None]
    # bounds that cut the drawn points roughly in half, and a far plane that cuts more
    x_cut = float(np.median(end[:, 0]))
    bounds = (x_cut, -1e3, -1e3, 1e3, 1e3, 1e3)
    far = float(np.percentile(every["ray_distance"], 80))
    inside = (end[:, 0] >= x_cut) & (every["ray_distance"] <= far)
    assert 0.2 < inside.mean() < 0.8  # the cut is a real one
    rays = draw_rays(frames, center, H, 1500, "lidar", np.random.default_rng(1), keep_inside=bounds, max_distance=far)
    end = rays["origins"] + rays["directions"] * rays["ray_distance"][:, None]
    assert len(rays["origins"]) == 1500
    assert (end[:, 0] >= x_cut - 1e-3).all() and (rays["ray_distance"] <= far + 1e-3).all()
    # the kept rays still land on their own LiDAR points and carry their own features
    world = _world_point_of_ray(frames, rays)
    np.testing.assert_allclose(end, transform_points(invert_transform(center.T_world_ego_lidar), world), atol=2e-3)
    for r in range(0, 1500, 97):
        cam = frames[rays["ray_slot"][r]].cameras[rays["ray_cam"][r]]
        np.testing.assert_allclose(rays["targets"][r], cam.ray_features[rays["ray_index"][r]], atol=2e-3)
    with pytest.raises(DataError, match="inside the grid"):
        draw_rays(frames, center, H, 10, "lidar", np.random.default_rng(0), keep_inside=(1e4, 1e4, 1e4, 2e4, 2e4, 2e4))


def test_window_lidar_is_each_return_in_ego_t0_and_one_sample_shares_it_with_rays_and_carving():
    scene = make_scene("once", n_keyframes=5, seed=6)
    H = 1
    frames = _windows(scene, H)[2]
    center = frames[H]
    lidar = window_lidar(frames, center)
    assert [len(row) for row in lidar] == [len(f.cameras) for f in frames]
    to_ego0 = invert_transform(center.T_world_ego_lidar)
    for f, row in zip(frames, lidar):
        for cam, cl in zip(f.cameras, row):
            np.testing.assert_allclose(cl.points, transform_points(to_ego0, cam.ray_world), atol=2e-3)
            np.testing.assert_allclose(np.linalg.norm(cl.directions, axis=1), 1.0, atol=1e-9)
            np.testing.assert_allclose(cl.distance, np.linalg.norm(cl.points - cl.origins, axis=1), rtol=1e-9)
    # the sample computes it once and passes it on: the same rays and labels as each function on its own
    g = GridConfig((-20.0, -20.0, -1.0, 20.0, 20.0, 5.0), (20, 20, 6))
    carving = {"grid": g, "step": 1.0, "margin": 1.0, "carve_rays": 300, "pixel_stride": 4}
    limits = {"keep_inside": (-15.0, -15.0, -1.0, 15.0, 15.0, 5.0), "max_distance": 18.0}
    sample = build_sample(SampleKey("once", 2), frames, horizon=H, n_rays=256, source="lidar", image_size=(48, 80),
                          rng=np.random.default_rng(3), carving=carving, **limits)
    rng = np.random.default_rng(3)
    rays = draw_rays(frames, center, H, 256, "lidar", rng, **limits)
    labels = lidar_carving_target(frames, center, rng=rng, **carving)
    np.testing.assert_array_equal(sample.origins, rays["origins"])
    np.testing.assert_array_equal(sample.ray_distance, rays["ray_distance"])
    np.testing.assert_array_equal(sample.occupancy_target, labels)
    assert (labels == 1).any() and (labels == 0).any()


def test_rays_spread_over_frames_and_cameras_and_clamp_at_scene_ends():
    scene = make_scene("spread", n_keyframes=5, seed=2)
    H = 3
    frames = _windows(scene, H)[0]  # offsets -3..-1 clamp to keyframe 0
    assert [f.index for f in frames] == [0, 0, 0, 0, 1, 2, 3]
    rays = draw_rays(frames, frames[H], H, 3000, "lidar", np.random.default_rng(1))
    counts = np.bincount(rays["ray_offset"] + H, minlength=2 * H + 1)
    assert (counts > 0).all()
    assert counts.sum() == 3000
    assert rays["targets"].dtype == np.float16 and rays["targets"].shape == (3000, 8)


def test_grid_rays_sample_the_feature_map():
    scene = make_scene("grid", n_keyframes=3, seed=3)
    frames = _windows(scene, 1)[1]
    rays = draw_rays(frames, frames[1], 1, 500, "grid", np.random.default_rng(2))
    assert np.isnan(rays["ray_distance"]).all()
    assert set(rays["ray_offset"].tolist()) == {-1, 0, 1}
    # every target is the bilinear feature of some integer pixel of a camera of the frame
    cam = frames[1].cameras[0]
    H, W = cam.image.shape[:2]
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    table = cam.features_at(np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)).astype(np.float16)
    sel = rays["ray_offset"] == 0
    hits = [(np.abs(table - t) == 0).all(axis=1).any() for t in rays["targets"][sel][:30]]
    assert np.mean(hits) > 0.1  # (rays of camera 0 among those; fake maps are equal across cameras)


def test_model_inputs_resize_and_scale_intrinsics():
    scene = make_scene("in", n_keyframes=1, image_hw=(48, 80))
    kf = scene.keyframes[0]
    images, K, T = model_inputs(kf, (24, 40))
    assert images.shape == (6, 24, 40, 3) and images.dtype == np.uint8
    np.testing.assert_allclose(K[0, 0, 0], kf.cameras[0].K[0, 0] / 2, rtol=1e-6)
    np.testing.assert_allclose(K[0, 0, 2], (kf.cameras[0].K[0, 2] + 0.5) / 2 - 0.5, rtol=1e-6)
    # T_ego0_cam of camera 0 = inv(T_world_ego_lidar) T_world_ego(cam) T_ego_cam
    c = kf.cameras[0]
    np.testing.assert_allclose(T[0], invert_transform(kf.T_world_ego_lidar) @ c.T_world_ego @ c.T_ego_cam,
                               atol=1e-6)


def test_build_sample_and_collate_shapes_and_reducer():
    scene = make_scene("b", n_keyframes=4, feature_dim=8)
    w = _windows(scene, 1)
    proj = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    samples = [build_sample(SampleKey("b", t), w[t], horizon=1, n_rays=64, source="lidar", image_size=(48, 80),
                            rng=np.random.default_rng(t), reduce=lambda x: x @ proj) for t in (0, 3)]
    batch = collate(samples)
    assert batch.images.shape == (2, 6, 3, 48, 80) and float(batch.images.max()) <= 1.0
    assert batch.targets.shape == (2, 64, 3)
    assert batch.origins.shape == (2, 64, 3) and batch.T_ego_cam.shape == (2, 6, 4, 4)
    assert batch.sample_tokens == ["b-kf0", "b-kf3"]
    # same seed -> same rays (determinism of sample content, independent of stream order)
    again = build_sample(SampleKey("b", 0), w[0], horizon=1, n_rays=64, source="lidar", image_size=(48, 80),
                         rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again.origins, samples[0].origins)
    # the reducer maps the drawn rays' teacher features: (R, 8) -> (R, 3)
    np.testing.assert_allclose(samples[0].targets.astype(np.float32), again.targets.astype(np.float32) @ proj,
                               rtol=1e-2, atol=1e-2)
    assert batch.occupancy_target is None and samples[0].occupancy_target is None


def test_no_lidar_rays_is_a_data_error_naming_the_sample():
    scene = make_scene("empty", n_keyframes=2, n_points=1)
    for kf in scene.keyframes:
        for cam in kf.cameras:
            cam.ray_uv = cam.ray_uv[:0]
            cam.ray_depth = cam.ray_depth[:0]
    frames = _windows(scene, 0)[0]
    with pytest.raises(DataError, match="empty-kf0"):
        draw_rays(frames, frames[0], 0, 10, "lidar", np.random.default_rng(0))


def test_rgb_targets_are_the_pixel_colours():
    scene = make_scene("rgb", n_keyframes=1)
    frames = _windows(scene, 0)[0]
    rays = draw_rays(frames, frames[0], 0, 50, "grid", np.random.default_rng(0), target="rgb")
    assert rays["targets"].shape == (50, 3)
    assert 0.0 <= float(rays["targets"].min()) and float(rays["targets"].max()) <= 1.0
    from langocc.pipeline.train.batch import sample_image

    img = np.zeros((4, 5, 3), np.uint8)
    img[2, 3] = 255
    np.testing.assert_allclose(sample_image(img, np.array([[3.0, 2.0], [3.5, 2.0]])), [[1, 1, 1], [0.5, 0.5, 0.5]])
