"""Rigid transforms and camera projection shared by every stage.

Conventions (used everywhere in langocc):

* ``T_a_b`` is a 4x4 float64 homogeneous matrix mapping points in frame ``b`` to frame ``a``:
  ``p_a = T_a_b @ p_b``. Frames: ``world`` (nuScenes "global"), ``ego`` (ego vehicle at a given timestamp),
  ``cam`` (OpenCV camera: x right, y down, z forward), ``lidar`` (LIDAR_TOP sensor frame).
* Quaternions are nuScenes order ``(w, x, y, z)``; rotations are computed with scipy.
* ``K`` is the 3x3 pinhole intrinsic matrix at the resolution of the image it belongs to.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_wxyz_to_matrix(q_wxyz) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion given as (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def matrix_to_quat_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation matrix."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return (q if w >= 0 else -q).tolist()


def make_transform(translation, rotation_wxyz) -> np.ndarray:
    """T = [[R(q), t], [0, 1]] from a nuScenes translation (m) and rotation quaternion (w, x, y, z)."""
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(rotation_wxyz)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: [[R^T, -R^T t], [0, 1]]."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T to (N, 3) points: p' = R p + t."""
    points = np.asarray(points)
    return points @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def project_points(K: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera-frame points: (u, v) = (fx x/z + cx, fy y/z + cy).

    Returns ``(uv, depth)`` with uv of shape (N, 2) and depth = z of shape (N,). Points with z <= 0 get
    non-finite or meaningless uv; callers mask them with ``depth > 0``.
    """
    points_cam = np.asarray(points_cam, dtype=np.float64)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points_cam @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) with pixel-centre alignment (OpenCV resize convention):

    fx' = sx fx, cx' = sx (cx + 0.5) - 0.5, and likewise for y.
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 2] = sx * (K2[0, 2] + 0.5) - 0.5
    K2[1, 1] *= sy
    K2[1, 2] = sy * (K2[1, 2] + 0.5) - 0.5
    return K2


def voxel_centres(bounds, shape) -> np.ndarray:
    """Voxel centres (X, Y, Z, 3) float64 of a grid over ``bounds`` = [x_min, y_min, z_min, x_max, y_max, z_max]
    with ``shape`` = (X, Y, Z) voxels: ``min + (idx + 0.5) * size``, ``size = (max - min) / shape`` per axis."""
    lo, hi = np.asarray(bounds[:3], dtype=np.float64), np.asarray(bounds[3:], dtype=np.float64)
    size = (hi - lo) / np.asarray(shape)
    axes = [lo[a] + (np.arange(shape[a]) + 0.5) * size[a] for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
