"""Plain records that the MCAP reader yields to every later stage (shape vocabulary: N points, H, W, X, Y, Z).

These are the only view downstream stages have of a scene: they never open the nuScenes tables.
All poses follow :mod:`langocc.geometry` (``T_a_b`` maps frame b to frame a, float64 4x4).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
"""The six nuScenes cameras, in the order the pipeline uses for camera indices (cam_index)."""

LIDAR_NAME = "LIDAR_TOP"


@dataclass
class CameraView:
    """One camera image at its own timestamp."""

    name: str  # e.g. "CAM_FRONT"
    sample_data_token: str
    timestamp_us: int  # the camera's own timestamp (microseconds)
    jpeg: bytes  # the original JPEG bytes, never re-encoded
    width: int
    height: int
    K: np.ndarray  # (3, 3) intrinsics at (width, height)
    T_world_ego: np.ndarray  # (4, 4) ego pose at this camera's timestamp
    T_ego_cam: np.ndarray  # (4, 4) camera extrinsics (OpenCV camera frame -> ego)
    instance_png: Optional[bytes] = None  # synthetic worlds only: uint16 PNG of per-pixel instance ids (0 = sky)


@dataclass
class LidarSweep:
    """The LIDAR_TOP point cloud of a keyframe, in the sensor frame."""

    sample_data_token: str
    timestamp_us: int
    points: np.ndarray  # (N, 5) float32: x, y, z, intensity, ring (nuScenes .pcd.bin layout)
    T_world_ego: np.ndarray  # (4, 4) ego pose at the LiDAR timestamp
    T_ego_lidar: np.ndarray  # (4, 4)
    lidarseg: Optional[np.ndarray] = None  # (N,) uint8 nuScenes lidarseg class index, when present
    instance_ids: Optional[np.ndarray] = None  # (N,) uint16 synthetic instance id per point (0 = none)


@dataclass
class Occ3DLabels:
    """Occ3D-nuScenes ground truth of one keyframe (ego frame of the LiDAR keyframe)."""

    semantics: np.ndarray  # (200, 200, 16) uint8, [x, y, z], 0..16 classes, 17 free
    mask_lidar: np.ndarray  # (200, 200, 16) uint8 {0, 1}
    mask_camera: np.ndarray  # (200, 200, 16) uint8 {0, 1}


@dataclass
class Keyframe:
    """One nuScenes sample (keyframe) with everything a later stage may need."""

    scene_token: str
    scene_name: str
    sample_token: str
    index: int  # keyframe index within the scene, 0-based, time-ordered
    timestamp_us: int  # sample timestamp (= LiDAR keyframe timestamp)
    split: str  # "train" / "val" / "test" / "mini_train" / ...
    cameras: dict[str, CameraView]  # keyed by camera name (CAMERA_NAMES order)
    lidar: Optional[LidarSweep] = None
    occ: Optional[Occ3DLabels] = None
    extras: dict = field(default_factory=dict)


@dataclass
class SceneInfo:
    """Scene-level metadata stored in each MCAP."""

    scene_token: str
    scene_name: str
    log_token: str
    location: str
    description: str
    split: str
    n_keyframes: int
    dataroot_version: str  # e.g. "v1.0-trainval" / "v1.0-synth"
    instances: Optional[list[dict]] = None  # synthetic worlds only: the instance table (see docs/synthetic-world.md)
