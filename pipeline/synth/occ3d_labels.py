"""Occ3D-nuScenes ground truth of a synthetic keyframe: semantics, mask_lidar, mask_camera.

Grid: [x_min, y_min, z_min, x_max, y_max, z_max] = [-40, -40, -1, 40, 40, 5.4] m, 200 x 200 x 16 voxels of
0.4 m, indexed [x, y, z] in the ego frame at the keyframe's LiDAR timestamp; voxel (i, j, k) has centre
min + (idx + 0.5) * 0.4. Labels 0..16 as Occ3D, 17 = free.

Semantics are exact, from the analytic geometry (not from accumulated LiDAR as in Occ3D):
* ground: the voxel of each column whose z range contains the ground height under the column centre gets the
  ground class there (one voxel thick, like Occ3D's surface voxels);
* objects: a voxel is occupied by a primitive part if its centre is within half a voxel (0.2 m) of the part,
  measured as a Chebyshev-style distance in the part's frame (see :func:`part_distance`). Objects overwrite
  the ground.

Masks (Occ3D never released its mask code; these are ours):
* :func:`camera_visibility_mask`: a voxel is camera-observed if its centre projects into some camera image and
  its distance from that camera centre is <= the largest ray-cast distance over the pixels of the voxel's image
  footprint + half a voxel diagonal (sky pixels have infinite distance, so the whole ray through the grid is
  observed, as Occ3D's camera ray casting through free space);
* :func:`lidar_visibility_mask`: the same with the LiDAR range image (nearest beam by elevation, nearest
  azimuth column; the beam must pass within the voxel's angular radius); beams without a return observe
  nothing (Occ3D casts LiDAR rays only to returned points).
"""
from __future__ import annotations

import cv2
import numpy as np

from langocc.geometry import invert_transform, transform_points
from langocc.geometry import voxel_centres as geometry_voxel_centres

from .constants import OCC3D_FREE
from .lidar import ELEVATIONS_DEG, N_AZIMUTH
from .world import World

GRID_BOUNDS = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
GRID_SHAPE = (200, 200, 16)
VOXEL_SIZE = 0.4
HALF_DIAGONAL = 0.5 * VOXEL_SIZE * np.sqrt(3.0)
OBJECT_RANGE = 75.0
"""Objects whose origin is farther than this from the ego are skipped (they cannot reach the grid)."""


def voxel_centres(bounds=GRID_BOUNDS, shape=GRID_SHAPE) -> np.ndarray:
    """Voxel centres (X, Y, Z, 3) float64 in the grid frame: min + (idx + 0.5) * size."""
    return geometry_voxel_centres(bounds, shape)


def part_distance(kind: str, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Approximate outside distance (<= 0 inside) of points (N, 3) in a primitive's frame.

    box: max_a(|p_a| - s_a/2); cylinder (axis z): max(r - s_x/2, |z| - s_z/2); cone (base diameter s_x at
    z = -s_z/2, apex at +s_z/2): max(r - s_x/2 (1/2 - z/s_z), |z| - s_z/2); ellipsoid: (|p / (s/2)| - 1) min(s)/2.
    """
    half = size / 2.0
    if kind == "box":
        return np.max(np.abs(p) - half, axis=1)
    r = np.hypot(p[:, 0], p[:, 1])
    if kind == "cylinder":
        return np.maximum(r - half[0], np.abs(p[:, 2]) - half[2])
    if kind == "cone":
        radius = half[0] * np.clip(0.5 - p[:, 2] / size[2], 0.0, 1.0)
        return np.maximum(r - radius, np.abs(p[:, 2]) - half[2])
    if kind == "ellipsoid":
        return (np.linalg.norm(p / half, axis=1) - 1.0) * half.min()
    raise ValueError(f"unknown primitive {kind!r}")


def voxelize(world: World, T_world_ego: np.ndarray, t: float, id_offset: int,
             centres_ego: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Occ3D semantics (X, Y, Z) uint8 and instance ids (X, Y, Z) uint16 of ``world`` at scene time ``t``
    in the ego frame ``T_world_ego`` (assumed level: roll = pitch = 0, as the synthetic ego always is)."""
    if centres_ego is None:
        centres_ego = voxel_centres()
    X, Y, Z, _ = centres_ego.shape
    sem = np.full((X, Y, Z), OCC3D_FREE, np.uint8)
    inst = np.zeros((X, Y, Z), np.uint16)
    zmin = GRID_BOUNDS[2]
    # ground: one voxel per column
    cols = transform_points(T_world_ego, centres_ego[:, :, 0].reshape(-1, 3))
    cls, height, ginst = world.ground.ground_at(cols[:, :2])
    k = np.floor((height - T_world_ego[2, 3] - zmin) / VOXEL_SIZE).astype(np.int64)
    ok = (cls != OCC3D_FREE) & (k >= 0) & (k < Z)
    ii, jj = np.divmod(np.nonzero(ok)[0], Y)
    sem[ii, jj, k[ok]] = cls[ok]
    inst[ii, jj, k[ok]] = (ginst[ok] + id_offset).astype(np.uint16)
    # objects
    T_ego_world = invert_transform(T_world_ego)
    lo = np.array(GRID_BOUNDS[:3])
    tol = 0.5 * VOXEL_SIZE
    for obj in world.objects():
        T_world_obj = obj.T_world_obj(t)
        if np.hypot(*(T_world_obj[:2, 3] - T_world_ego[:2, 3])) > OBJECT_RANGE:
            continue
        T_ego_obj = T_ego_world @ T_world_obj
        for part in obj.model.parts:
            if not part.voxelize:
                continue
            T_ego_part = T_ego_obj @ part.T_obj_part
            radius = 0.5 * np.linalg.norm(part.size) + tol
            c = T_ego_part[:3, 3]
            i0 = np.maximum(np.floor((c - radius - lo) / VOXEL_SIZE).astype(int), 0)
            i1 = np.minimum(np.ceil((c + radius - lo) / VOXEL_SIZE).astype(int), (X, Y, Z))
            if np.any(i1 <= i0):
                continue
            block = centres_ego[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
            local = (block.reshape(-1, 3) - c) @ T_ego_part[:3, :3]
            hit = (part_distance(part.kind, local, part.size) <= tol).reshape(block.shape[:3])
            sem[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]][hit] = obj.occ3d_class
            inst[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]][hit] = id_offset + obj.local_id
    return sem, inst


def _transform_columns(T: np.ndarray, cols: tuple[np.ndarray, np.ndarray, np.ndarray], rows=(0, 1, 2)):
    """Rows of (x', y', z') = R (x, y, z) + t for float32 coordinate columns (N,) each (cheaper than
    (N, 3) @ (3, 3))."""
    T = np.asarray(T, np.float64)
    x, y, z = cols
    return tuple((np.float32(T[r, 0]) * x + np.float32(T[r, 1]) * y + np.float32(T[r, 2]) * z
                  + np.float32(T[r, 3])) for r in rows)


def _columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(points, np.float32)
    return np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), np.ascontiguousarray(p[:, 2])


FOOTPRINT_LEVELS = (0, 1, 2, 3, 4, 6, 8, 12, 16)
"""Pixel radii of the max-filtered distance images used for a voxel's image footprint (capped at 16 px)."""


def footprint_max_images(distance_image: np.ndarray, levels=FOOTPRINT_LEVELS) -> np.ndarray:
    """(n_levels, H, W): the distance image max-filtered over (2r+1)^2 windows for each radius r in ``levels``."""
    D = np.where(np.isfinite(distance_image), distance_image, np.float32(1e9)).astype(np.float32)
    return np.stack([D if r == 0 else cv2.dilate(D, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) for r in levels])


def camera_candidates(points_ego: np.ndarray, T_ego_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                      margin_deg: float = 10.0, near: float = 4.5) -> np.ndarray:
    """Indices of the points that a camera near its nominal pose ``T_ego_cam`` can see: within ``near`` metres,
    or inside the field of view widened by ``margin_deg``. Between the camera's and the LiDAR's timestamps the ego
    moves < 0.5 m and turns < 1 deg, which shifts a point >= 4.5 m away by < 7 deg, so the margin is safe."""
    x, y, z = _transform_columns(invert_transform(T_ego_cam), _columns(points_ego))

    def widened(tan_half: float) -> np.float32:  # tan(half angle + margin), "everything" past 89 deg
        angle = np.arctan(tan_half) + np.radians(margin_deg)
        return np.float32(np.tan(angle) if angle < np.radians(89.0) else 1e9)

    tan_u = widened(max(K[0, 2] + 0.5, width - 0.5 - K[0, 2]) / K[0, 0])
    tan_v = widened(max(K[1, 2] + 0.5, height - 0.5 - K[1, 2]) / K[1, 1])
    inside = (z > 0) & (np.abs(x) <= tan_u * z) & (np.abs(y) <= tan_v * z)
    return np.nonzero(inside | (x * x + y * y + z * z < near * near))[0]


def camera_visibility_mask(points_ego: np.ndarray, T_ego_cams: list[np.ndarray], Ks: list[np.ndarray],
                           distance_images: list[np.ndarray], tolerance: float = HALF_DIAGONAL,
                           half_size: float = 0.5 * VOXEL_SIZE, candidates: list[np.ndarray] | None = None
                           ) -> np.ndarray:
    """Boolean (N,): voxel (centre ``points_ego``) observed by some camera.

    For camera c with distance image D_c (H, W) (metres along each pixel ray, inf = sky): p_c = T_cam_ego p,
    (u, v) = round(K p_c / z). Some pixel ray reaches the voxel iff z > 0, (u, v) is inside the image and
    |p_c| <= max_{window} D_c + tolerance, the max taken over the pixels of the voxel's image footprint, a
    square of radius r = half_size * f / z pixels (rounded down to a level of :data:`FOOTPRINT_LEVELS`).
    The window matters at grazing angles, where neighbouring pixel rays hit the ground metres apart.
    ``candidates`` (one index array per camera, see :func:`camera_candidates`) restricts the work to points the
    camera may see; the result is the same.
    """
    cols = _columns(points_ego)
    seen = np.zeros(len(cols[0]), bool)
    levels = np.array(FOOTPRINT_LEVELS)
    for c, (T_ego_cam, K, D) in enumerate(zip(T_ego_cams, Ks, distance_images)):
        T_cam_ego = invert_transform(T_ego_cam)
        if candidates is None:
            (z,) = _transform_columns(T_cam_ego, cols, rows=(2,))
            idx = np.nonzero(z > 1e-3)[0]
        else:
            cand = candidates[c]
            (z,) = _transform_columns(T_cam_ego, tuple(col[cand] for col in cols), rows=(2,))
            idx = cand[z > 1e-3]
        x, y, z = _transform_columns(T_cam_ego, tuple(c[idx] for c in cols))
        H, W = D.shape
        u = np.rint(np.float32(K[0, 0]) * x / z + np.float32(K[0, 2])).astype(np.int32)
        v = np.rint(np.float32(K[1, 1]) * y / z + np.float32(K[1, 2])).astype(np.int32)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        if not inside.any():
            continue
        idx, u, v, x, y, z = idx[inside], u[inside], v[inside], x[inside], y[inside], z[inside]
        radius_px = np.float32(half_size * K[0, 0]) / z
        level = np.searchsorted(levels, radius_px, side="right") - 1
        Dmax = footprint_max_images(D)
        dist = np.sqrt(x * x + y * y + z * z)
        seen[idx[dist <= Dmax[level, v, u] + tolerance]] = True
    return seen


def lidar_beam_lookup(points_ego: np.ndarray, T_ego_lidar: np.ndarray, elevations_deg: np.ndarray = ELEVATIONS_DEG,
                      n_azimuth: int = N_AZIMUTH, tolerance: float = HALF_DIAGONAL):
    """The part of :func:`lidar_visibility_mask` that does not depend on the sweep: (index (M,) of the points a
    beam passes through, beam b (M,), column j (M,), range r (M,)). The grid and the sensor are fixed in the ego
    frame of the keyframe, so a scene computes this once."""
    x, y, z = _transform_columns(invert_transform(T_ego_lidar), _columns(points_ego))
    r = np.sqrt(x * x + y * y + z * z)
    e = np.degrees(np.arctan2(z, np.sqrt(x * x + y * y)))
    a = np.mod(np.arctan2(y, x), np.float32(2 * np.pi))
    j = np.mod(np.round(a / (2 * np.pi / n_azimuth)).astype(np.int64), n_azimuth)
    step = (elevations_deg[-1] - elevations_deg[0]) / (len(elevations_deg) - 1)
    assert np.allclose(np.diff(elevations_deg), step), "beam elevations must be evenly spaced"
    b = np.clip(np.round((e - elevations_deg[0]) / step).astype(np.int64), 0, len(elevations_deg) - 1)
    close = np.abs(e - elevations_deg[b]) <= np.degrees(np.arctan2(tolerance, np.maximum(r, 1e-9)))
    idx = np.nonzero(close)[0]
    return idx, b[idx], j[idx], r[idx]


def lidar_visibility_mask(points_ego: np.ndarray, T_ego_lidar: np.ndarray, range_image: np.ndarray,
                          elevations_deg: np.ndarray = ELEVATIONS_DEG, n_azimuth: int = N_AZIMUTH,
                          tolerance: float = HALF_DIAGONAL, lookup=None) -> np.ndarray:
    """Boolean (N,): point observed by the LiDAR sweep.

    With p_l = T_lidar_ego p, r = |p_l|, elevation e and azimuth a: take the beam b nearest in elevation and
    column j = round(a / (2 pi / n_azimuth)) (elevations evenly spaced); observed iff
    |e - e_b| <= atan(tolerance / r) (the beam passes through the voxel) and r <= range_image[b, j] + tolerance
    (inf = no return observes nothing). ``lookup`` = :func:`lidar_beam_lookup` of the same points, if at hand.
    """
    idx, b, j, r = lookup if lookup is not None else lidar_beam_lookup(points_ego, T_ego_lidar, elevations_deg,
                                                                       n_azimuth, tolerance)
    rng = range_image[b, j]
    seen = np.zeros(len(points_ego), bool)
    seen[idx[np.isfinite(rng) & (r <= rng + tolerance)]] = True
    return seen
