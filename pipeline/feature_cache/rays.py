"""Rays of the feature cache: LiDAR keyframe points projected into a camera."""
from __future__ import annotations

import numpy as np

from langocc.geometry import invert_transform, project_points, transform_points


def lidar_rays(points_lidar: np.ndarray, T_world_ego_lidar: np.ndarray, T_ego_lidar: np.ndarray,
               T_world_ego_cam: np.ndarray, T_ego_cam: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
               min_depth: float = 1.0, max_depth: float | None = None):
    """Project LiDAR points into a camera image taken at another time.

    ``p_cam = inv(T_ego_cam) inv(T_world_ego(t_cam)) T_world_ego(t_lidar) T_ego_lidar p_lidar`` (lidar ->
    ego(t_lidar) -> world -> ego(t_cam) -> cam), ``(u, v) = K p_cam / z``. A point is kept if
    ``z > min_depth`` (and ``z <= max_depth`` if given) and ``-0.5 <= u < W - 0.5``, ``-0.5 <= v < H - 0.5``
    (inside the image area, pixel centres at integers).

    Args:
        points_lidar: (N, >=3) points in the LiDAR frame.
        K: (3, 3) intrinsics at image size ``image_hw`` = (H, W).
    Returns:
        uv (M, 2) float32 pixel coordinates, depth (M,) float32 camera z, index (M,) int32 into the points.
    """
    T_cam_lidar = (invert_transform(T_ego_cam) @ invert_transform(T_world_ego_cam) @ T_world_ego_lidar
                   @ T_ego_lidar)
    p_cam = transform_points(T_cam_lidar, np.asarray(points_lidar, np.float64)[:, :3])
    uv, z = project_points(K, p_cam)
    H, W = image_hw
    keep = z > min_depth
    if max_depth is not None:
        keep &= z <= max_depth
    with np.errstate(invalid="ignore"):
        keep &= (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    idx = np.nonzero(keep)[0]
    return uv[idx].astype(np.float32), z[idx].astype(np.float32), idx.astype(np.int32)
