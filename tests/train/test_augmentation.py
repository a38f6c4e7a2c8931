"""Training-time augmentation (langocc.augmentation): the warped images and intrinsics agree with one another,
the BEV flip mirrors cameras, rays and carving labels alike, and the trainer applies both."""
import numpy as np
import pytest
import torch
from fake_cache import CountingScenes, make_scene

from langocc.augmentation import (BdaFlip, augment_inputs, check_bda_grid, draw_bda, flip_pose, flip_vectors,
                                  flip_volume, ida_matrix, warp_image)
from langocc.config import AugmentConfig, GridConfig, load_config
from langocc.errors import ConfigError
from langocc.geometry import invert_transform, transform_points
from langocc.lidar_carving import OCCUPIED, carve_occupancy
from langocc.model.langocc_net import resize_inputs
from langocc.pipeline.train.batch import build_sample
from langocc.pipeline.train.stream import SampleKey, temporal_windows
from langocc.pipeline.train.trainer import Trainer

AUTHORS = dict(resize=(-0.06, 0.11), rotate_deg=5.4, flip=True)  # the authors' config


def _centroid(image: np.ndarray) -> np.ndarray:
    """Intensity-weighted centre (u, v) of a single-channel image, in pixel-centre coordinates."""
    v, u = np.mgrid[:image.shape[0], :image.shape[1]]
    w = image.astype(np.float64)
    return np.array([(u * w).sum(), (v * w).sum()]) / w.sum()


def _homog(A, u):
    q = A @ np.array([u[0], u[1], 1.0])
    return q[:2] / q[2]


@pytest.mark.parametrize("seed", range(6))
def test_the_warp_moves_the_content_of_pixel_u_to_A_u(seed):
    H, W = 48, 80
    A = ida_matrix(np.random.default_rng(seed), (H, W), **AUTHORS)
    img = np.zeros((H, W), np.float32)
    img[19:22, 29:32] = 1.0  # a 3 x 3 blob centred on pixel (30, 20)
    moved = warp_image(img, A)
    np.testing.assert_allclose(_centroid(moved), _homog(A, (30.0, 20.0)), atol=0.15)


def test_draws_stay_in_their_ranges_and_off_is_the_identity():
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(ida_matrix(rng, (48, 80)), np.eye(3))
    As = [ida_matrix(rng, (48, 80), **AUTHORS) for _ in range(300)]
    scale = np.array([np.sqrt(abs(np.linalg.det(A[:2, :2]))) for A in As])
    assert 0.94 - 1e-9 <= scale.min() and scale.max() <= 1.11 + 1e-9 and scale.std() > 0.03
    flipped = np.array([np.linalg.det(A[:2, :2]) < 0 for A in As])
    assert 0.35 < flipped.mean() < 0.65
    angle = np.degrees([np.arctan2(abs(A[1, 0]), abs(A[0, 0])) for A in As])
    assert angle.max() <= 5.4 + 1e-6 and angle.max() > 4.0
    # scale 1.1, no rotation, no flip: the bottom edge (v = H - 0.5) stays (crop from the top), the left edge
    # (u = -0.5) moves left by the random crop offset in [0, 0.1 W]
    A = ida_matrix(rng, (48, 80), resize=(0.1, 0.1))
    assert _homog(A, (0, 47.5))[1] == pytest.approx(47.5) and _homog(A, (0, -0.5))[1] == pytest.approx(-0.5 - 4.8)
    assert -8.0 - 1e-9 <= _homog(A, (-0.5, 0))[0] + 0.5 <= 1e-9


def test_augmented_intrinsics_project_a_camera_point_onto_its_warped_pixel():
    H, W = 48, 80
    K = np.array([[50.0, 0, 39.5], [0, 50.0, 23.5], [0, 0, 1]])
    x = np.linalg.inv(K) @ np.array([30.0, 20.0, 1.0]) * 9.0  # a camera point that projects to pixel (30, 20)
    img = np.zeros((1, H, W, 3), np.uint8)
    img[0, 19:22, 29:32] = 255
    for seed in range(4):
        out, K2, A = augment_inputs(img, K[None].astype(np.float32), np.random.default_rng(seed), **AUTHORS)
        np.testing.assert_allclose(A[0] @ K, K2[0], rtol=1e-5, atol=1e-4)
        p = K2[0].astype(np.float64) @ x
        np.testing.assert_allclose(_centroid(out[0, ..., 0]), p[:2] / p[2], atol=0.15)


def test_resize_rescales_a_general_intrinsic_matrix():
    K = np.array([[50.0, 0, 39.5], [0, 50.0, 23.5], [0, 0, 1]])
    A = ida_matrix(np.random.default_rng(1), (48, 80), **AUTHORS)
    x = np.array([2.0, -0.5, 7.0])
    for Kin in (K, A @ K):
        _, K2 = resize_inputs(torch.zeros(1, 1, 3, 48, 80), torch.tensor(Kin, dtype=torch.float64)[None, None],
                              (24, 40))
        p, q = Kin @ x, K2[0, 0].numpy() @ x
        u = p[:2] / p[2]
        np.testing.assert_allclose(q[:2] / q[2], (u + 0.5) / 2 - 0.5, atol=1e-9)


def test_the_bev_flip_keeps_every_camera_seeing_the_same_points():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = [1.0, -2.0, 1.5]
    pts = rng.normal(size=(20, 3)) * 10
    for flip in (BdaFlip(True, False), BdaFlip(False, True), BdaFlip(True, True)):
        np.testing.assert_allclose(transform_points(invert_transform(flip_pose(T, flip)), flip_vectors(pts, flip)),
                                   transform_points(invert_transform(T), pts), atol=1e-9)
    assert draw_bda(rng, False).identity
    draws = [draw_bda(rng, True) for _ in range(400)]
    assert 0.4 < np.mean([d.flip_x for d in draws]) < 0.6 and 0.4 < np.mean([d.flip_y for d in draws]) < 0.6


def test_flipped_carving_labels_are_the_carving_of_the_mirrored_returns():
    grid = GridConfig((-8.0, -6.0, -1.0, 8.0, 6.0, 3.0), (16, 12, 4))
    rng = np.random.default_rng(2)
    o = np.array([0.3, -0.2, 1.5])
    p = rng.uniform([-9, -7, -1], [9, 7, 3], size=(300, 3))
    labels = carve_occupancy(o, p, grid, step=0.25, margin=0.5)
    for flip in (BdaFlip(True, False), BdaFlip(False, True), BdaFlip(True, True)):
        mirrored = carve_occupancy(flip_vectors(o, flip), flip_vectors(p, flip), grid, step=0.25, margin=0.5)
        same = flip_volume(labels, flip) == mirrored
        assert (same[mirrored == OCCUPIED]).all() and same.mean() > 0.995  # free: sample spacing at the edges
    check_bda_grid(grid.bounds)
    with pytest.raises(ConfigError, match="symmetric about 0 in y"):
        check_bda_grid((-40.0, -30.0, -1.0, 40.0, 40.0, 5.4))


def test_build_sample_augments_inputs_and_mirrors_rays_but_keeps_targets():
    scene = make_scene("aug", n_keyframes=3, feature_dim=8, image_hw=(48, 80))
    frames = dict(temporal_windows(scene.keyframes, 1))[1]
    g = GridConfig((-20.0, -20.0, -1.0, 20.0, 20.0, 5.0), (20, 20, 6))
    carving = {"grid": g, "step": 1.0, "margin": 1.0, "carve_rays": 500}
    common = dict(horizon=1, n_rays=64, source="lidar", image_size=(48, 80), carving=carving)
    plain = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), **common)
    cfg = AugmentConfig(ida_resize=(-0.06, 0.11), ida_rotate_deg=5.4, ida_flip=True, bda_flip=True)
    seen = set()
    for seed in range(6):
        aug = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), augment=cfg,
                           augment_rng=np.random.default_rng(seed), **common)
        np.testing.assert_array_equal(aug.targets, plain.targets)  # rays and targets do not depend on it
        np.testing.assert_array_equal(aug.ray_distance, plain.ray_distance)
        f = np.sign(aug.origins[:, :2] * plain.origins[:, :2]).mean(0)  # +1 kept, -1 mirrored, per axis
        assert set(np.round(f, 3)) <= {1.0, -1.0}
        flip = BdaFlip(bool(f[0] < 0), bool(f[1] < 0))
        seen.add((flip.flip_x, flip.flip_y))
        np.testing.assert_allclose(aug.directions, flip_vectors(plain.directions, flip), atol=1e-6)
        np.testing.assert_allclose(aug.T_ego0_cam, flip_pose(plain.T_ego0_cam, flip), atol=1e-6)
        np.testing.assert_array_equal(aug.occupancy_target, flip_volume(plain.occupancy_target, flip))
        assert not np.array_equal(aug.images, plain.images) and not np.allclose(aug.K, plain.K)
    assert len(seen) >= 3  # both axes and their combinations are drawn
    with pytest.raises(ValueError, match="augment_rng"):
        build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), augment=cfg, **common)


def _cfg(**augment):
    return load_config("tiny", {"model": {"feature_dim": 8}, "data": {"rays_per_sample": 128, "augment": augment},
                                "train": {"max_steps": 3, "checkpoint_every": 3, "log_every": 1}})


def _source():
    return CountingScenes([make_scene(f"s{i}", n_keyframes=3, seed=i, image_hw=(64, 112), n_points=800)
                           for i in range(2)])


def test_the_trainer_augments_deterministically_and_refuses_bad_settings(tmp_path):
    on = dict(ida_resize=[-0.06, 0.11], ida_rotate_deg=5.4, ida_flip=True, bda_flip=True)
    a = Trainer(_cfg(**on), _source(), tmp_path / "a").fit()
    b = Trainer(_cfg(**on), _source(), tmp_path / "b").fit()
    plain = Trainer(_cfg(), _source(), tmp_path / "plain").fit()
    la, lb, lp = ([round(h["loss"], 6) for h in r.history] for r in (a, b, plain))
    assert la == lb and la != lp
    bad = _cfg(bda_flip=True)
    bad.grid.bounds = (-40.0, -30.0, -1.0, 40.0, 40.0, 5.4)
    with pytest.raises(ConfigError, match="bda_flip: the grid must be symmetric about 0 in y"):
        Trainer(bad, _source(), tmp_path / "bad")
    with pytest.raises(ConfigError, match=r"ida_resize=\[0.1, -0.1\]"):
        Trainer(_cfg(ida_resize=[0.1, -0.1]), _source(), tmp_path / "bad2")


def test_previous_keyframes_cameras_are_warped_after_the_current_ones_and_leave_their_draws_alone():
    """With data.num_input_frames > 1 the current keyframe's cameras draw their IDA first, so they and their K are
    those of the same sample without previous keyframes; t-1's cameras are appended, warped too."""
    scene = make_scene("aug", n_keyframes=3, feature_dim=8, image_hw=(48, 80))
    frames = dict(temporal_windows(scene.keyframes, 1))[1]
    common = dict(horizon=1, n_rays=64, source="lidar", image_size=(48, 80),
                  augment=AugmentConfig(ida_resize=(-0.06, 0.11), ida_rotate_deg=5.4, ida_flip=True, bda_flip=True))
    one = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5),
                       augment_rng=np.random.default_rng(3), **common)
    two = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5),
                       augment_rng=np.random.default_rng(3), previous=[frames[0]], **common)
    plain = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), previous=[frames[0]],
                         **{**common, "augment": None})
    n = len(frames[1].cameras)
    assert two.images.shape[0] == 2 * n
    np.testing.assert_array_equal(two.images[:n], one.images)
    np.testing.assert_allclose(two.K[:n], one.K)
    assert not np.allclose(two.K[n:], plain.K[n:])  # t-1's cameras are warped as well
    np.testing.assert_allclose(two.T_ego0_cam[:n], one.T_ego0_cam, atol=1e-6)


def test_the_sample_carries_the_ida_affine_and_the_bev_flip_for_the_camera_aware_depth_net(tmp_path):
    """K = ida K_unaugmented and T = diag(F, 1) T_unaugmented; without augmentation both are absent (the identity);
    the collated batch gives samples without a draw the identity; the camera-aware net trains with them."""
    from langocc.pipeline.train.batch import collate

    scene = make_scene("aug", n_keyframes=3, feature_dim=8, image_hw=(48, 80))
    frames = dict(temporal_windows(scene.keyframes, 1))[1]
    common = dict(horizon=1, n_rays=64, source="lidar", image_size=(48, 80))
    plain = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), previous=[frames[0]], **common)
    assert plain.ida is None and plain.bda is None
    cfg = AugmentConfig(ida_resize=(-0.06, 0.11), ida_rotate_deg=5.4, ida_flip=True, bda_flip=True)
    aug = build_sample(SampleKey("aug", 1), frames, rng=np.random.default_rng(5), previous=[frames[0]],
                       augment=cfg, augment_rng=np.random.default_rng(2), **common)
    assert aug.ida.shape == (len(aug.K), 3, 3) and aug.bda.shape == (3, 3)
    np.testing.assert_allclose(aug.ida @ plain.K, aug.K, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(flip_pose(plain.T_ego0_cam, BdaFlip(aug.bda[0, 0] < 0, aug.bda[1, 1] < 0)),
                               aug.T_ego0_cam, atol=1e-6)
    batch = collate([aug, plain])
    assert torch.equal(batch.ida[1], torch.eye(3).expand(len(aug.K), 3, 3)) and torch.equal(batch.bda[1], torch.eye(3))
    assert collate([plain]).ida is None
    on = dict(ida_resize=[-0.06, 0.11], ida_rotate_deg=5.4, ida_flip=True, bda_flip=True)
    camera = _cfg(**on)
    camera.model.depth_net = "camera_aware"
    run = Trainer(camera, _source(), tmp_path / "camera").fit()
    assert len(run.history) == 3 and all(np.isfinite(h["loss"]) for h in run.history)


def test_the_paper_lifting_trains_at_toy_size_with_augmentation(tmp_path):
    """The paper preset's lifting (3 input keyframes, t-2 the stereo reference, BEVStereo's cost, the camera-aware
    depth net, the concatenated volumes) with the authors' augmentation, at the tiny preset's sizes: the trainer
    streams the keyframes, steps, and the checkpoint reloads for evaluation with one and with three keyframes."""
    from fixtures.stereo import moving_rig
    from langocc.pipeline.formats.checkpoint import load_model

    over = {"model": {"feature_dim": 8, "temporal_stereo": True, "stereo_cost": "authors",
                      "depth_net": "camera_aware", "depth_aspp_channels": 8, "temporal_fusion": "concat",
                      "stereo_reference_frame": True},
            "data": {"rays_per_sample": 128, "num_input_frames": 3,
                     "augment": dict(ida_resize=[-0.06, 0.11], ida_rotate_deg=5.4, ida_flip=True, bda_flip=True)},
            "train": {"max_steps": 2, "checkpoint_every": 2, "log_every": 1}}
    run = Trainer(load_config("tiny", over), CountingScenes([make_scene("s0", n_keyframes=4, image_hw=(64, 112),
                                                                          n_points=800)]), tmp_path / "run").fit()
    assert len(run.history) == 2 and all(np.isfinite(h["loss"]) for h in run.history)
    net, cfg, _ = load_model(tmp_path / "run" / "checkpoint.pt")
    K, T = moving_rig(3)
    with torch.no_grad():
        three = net.eval()(torch.rand(1, 18, 3, 64, 112), K, T, n_frames=3)
        one = net(torch.rand(1, 6, 3, 64, 112), K[:, :6], T[:, :6], n_frames=1)
    assert three.is_finite() and one.is_finite()
