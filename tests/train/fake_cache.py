"""Small in-memory scenes with the attribute names of the feature-cache reader API (CachedScene/Keyframe/Camera).

A world of random 3D points seen by 6 cameras on an ego that drives along x and turns slowly; each camera's
``ray_uv``/``ray_depth`` are the world points projected into it (the LiDAR-projected pixels of the real cache),
the stored feature map a smooth function of the pixel (bilinear ``features_at``) and, as in the real cache,
``ray_features = features_at(ray_uv)``. ``ray_world`` (the world point behind each ray) exists for tests only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from langocc.geometry import invert_transform, make_transform, project_points, transform_points

CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAM_YAW_DEG = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def yaw_quat(deg: float) -> list[float]:
    h = np.deg2rad(deg) / 2
    return [np.cos(h), 0.0, 0.0, np.sin(h)]


def cam_extrinsics(yaw_deg: float) -> np.ndarray:
    """T_ego_cam of a camera at 1.5 m height looking horizontally along ego yaw ``yaw_deg`` (OpenCV axes)."""
    # camera z (forward) = ego x rotated by yaw; camera x (right) = -ego y rotated; camera y (down) = -ego z
    R_ego_cam_base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R_yaw = make_transform([0, 0, 0], yaw_quat(yaw_deg))[:3, :3]
    T = np.eye(4)
    T[:3, :3] = R_yaw @ R_ego_cam_base
    T[:3, 3] = [1.0, 0.0, 1.5]
    return T


@dataclass
class FakeCamera:
    name: str
    cam_index: int
    timestamp_us: int
    image: np.ndarray
    K: np.ndarray
    T_world_ego: np.ndarray
    T_ego_cam: np.ndarray
    ray_uv: np.ndarray
    ray_depth: np.ndarray
    point_features: np.ndarray  # (M, L) per-point features (tests only)
    ray_world: np.ndarray  # (M, 3) the world point behind each ray (tests only; not in the real API)
    feature_dim: int = 8
    reads: Optional[list] = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the image, as in the real cache."""
        return tuple(self.image.shape[:2])

    @property
    def ray_features(self) -> np.ndarray:
        """As in the real cache: the stored map sampled at ray_uv."""
        return self.features_at(self.ray_uv)

    def feature_map(self) -> np.ndarray:
        h, w = self.image.shape[0] // 4, self.image.shape[1] // 4
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        return np.stack([np.sin(0.3 * ii + k) + np.cos(0.2 * jj * (k + 1)) for k in range(self.feature_dim)],
                        axis=-1).astype(np.float32)

    def features_at(self, uv: np.ndarray) -> np.ndarray:
        fmap = self.feature_map()
        h, w = fmap.shape[:2]
        H, W = self.image.shape[:2]
        x = (uv[:, 0] + 0.5) * w / W - 0.5
        y = (uv[:, 1] + 0.5) * h / H - 0.5
        x0 = np.clip(np.floor(x).astype(int), 0, w - 1)
        y0 = np.clip(np.floor(y).astype(int), 0, h - 1)
        x1, y1 = np.clip(x0 + 1, 0, w - 1), np.clip(y0 + 1, 0, h - 1)
        fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
        return ((1 - fx) * (1 - fy) * fmap[y0, x0] + fx * (1 - fy) * fmap[y0, x1] + (1 - fx) * fy * fmap[y1, x0]
                + fx * fy * fmap[y1, x1]).astype(np.float32)


@dataclass
class FakeKeyframe:
    sample_token: str
    index: int
    timestamp_us: int
    T_world_ego_lidar: np.ndarray
    cameras: list
    gt_ref: tuple = ("", "")


@dataclass
class FakeScene:
    scene_name: str
    scene_token: str
    split: str
    keyframes: list = field(default_factory=list)

    @property
    def n_keyframes(self) -> int:
        return len(self.keyframes)


def ego_pose(t_s: float) -> np.ndarray:
    """T_world_ego at time t (s): 5 m/s along a gentle left curve."""
    return make_transform([5.0 * t_s, 0.3 * t_s**2, 0.0], yaw_quat(4.0 * t_s))


def make_scene(name: str, n_keyframes: int = 5, image_hw=(48, 80), feature_dim: int = 8, seed: int = 0,
               n_points: int = 3000) -> FakeScene:
    rng = np.random.default_rng(seed)
    pts_world = np.concatenate([rng.uniform([-20, -20, 0], [45, 20, 4], size=(n_points, 3))])
    point_feat = np.stack([np.sin(pts_world @ rng.normal(size=3) + k) for k in range(feature_dim)], axis=1)
    point_feat = (point_feat / np.linalg.norm(point_feat, axis=1, keepdims=True)).astype(np.float32)
    H, W = image_hw
    K = np.array([[W * 0.6, 0, (W - 1) / 2], [0, W * 0.6, (H - 1) / 2], [0, 0, 1.0]])
    scene = FakeScene(name, f"tok-{name}", "train")
    for i in range(n_keyframes):
        t_lidar = 0.5 * i
        T_world_ego_lidar = ego_pose(t_lidar)
        cams = []
        for c, (cname, yaw) in enumerate(zip(CAMS, CAM_YAW_DEG)):
            t_cam = t_lidar + 0.01 * (c + 1)  # cameras fire slightly after the LiDAR, as in nuScenes
            T_world_ego = ego_pose(t_cam)
            T_ego_cam = cam_extrinsics(yaw)
            T_cam_world = invert_transform(T_world_ego @ T_ego_cam)
            p_cam = transform_points(T_cam_world, pts_world)
            uv, z = project_points(K, p_cam)
            ok = (z > 1.0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
            image = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
            cams.append(FakeCamera(cname, c, int(t_cam * 1e6), image, K.copy(), T_world_ego, T_ego_cam,
                                   uv[ok].astype(np.float32), z[ok].astype(np.float32), point_feat[ok],
                                   pts_world[ok], feature_dim))
        scene.keyframes.append(FakeKeyframe(f"{name}-kf{i}", i, int(t_lidar * 1e6), T_world_ego_lidar, cams))
    return scene


class CountingScenes:
    """Serves scenes keyframe by keyframe and counts how often each keyframe is pulled."""

    def __init__(self, scenes: list[FakeScene]):
        self.scenes = {s.scene_name: s for s in scenes}
        self.reads: dict[tuple[str, int], int] = {}
        self.held_max = 0

    def lengths(self):
        from langocc.pipeline.train.stream import SceneLength

        return [SceneLength(s.scene_name, s.n_keyframes) for s in self.scenes.values()]

    def iter_keyframes(self, name: str):
        for kf in self.scenes[name].keyframes:
            self.reads[(name, kf.index)] = self.reads.get((name, kf.index), 0) + 1
            yield kf


def tiny_train_config(train: Optional[dict] = None, data: Optional[dict] = None, loss: Optional[dict] = None):
    """The ``tiny`` preset as the trainer tests run it: L = 8, 128 rays per sample, 4 steps, a checkpoint every 2
    steps, every step logged; ``train`` / ``data`` / ``loss`` override more keys."""
    from langocc.config import load_config

    over = {"model": {"feature_dim": 8}, "data": {"rays_per_sample": 128, **(data or {})},
            "train": {"max_steps": 4, "checkpoint_every": 2, "log_every": 1, **(train or {})}}
    if loss:
        over["loss"] = loss
    return load_config("tiny", over)


def two_scene_source() -> CountingScenes:
    """Two 3-keyframe scenes of 64 x 112 images and 800 points (the trainer tests' data)."""
    return CountingScenes([make_scene(f"s{i}", n_keyframes=3, seed=i, image_hw=(64, 112), n_points=800)
                           for i in range(2)])


def rounded_losses(history) -> list[float]:
    """A run's logged losses, rounded to 6 decimals (for equality between runs)."""
    return [round(h["loss"], 6) for h in history]


def cut_after_step_2(full_run, cut_run) -> None:
    """Copy a 4-step run with a checkpoint every 2 steps to ``cut_run`` as if it had crashed right after the step-2
    checkpoint (what ``--resume`` then finds)."""
    import shutil
    from pathlib import Path

    shutil.copytree(full_run, cut_run)
    ck = Path(cut_run) / "checkpoints"
    (ck / "step_0000004.pt").unlink()
    shutil.copy(ck / "step_0000002.pt", ck / "last.pt")
    (Path(cut_run) / "checkpoint.pt").unlink()
