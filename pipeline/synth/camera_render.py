"""Render one pinhole camera by casting a ray through every pixel centre: RGB, instance ids and ray depth.

Pixel (row v, column u) has its centre at image coordinates (u, v) (OpenCV convention, the one
``langocc.geometry.project_points`` uses); its ray in the camera frame is ((u - cx) / fx, (v - cy) / fy, 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import MeshScene, cast_nearest
from .shading import shade_surfaces, sky_colour


@dataclass
class CameraRender:
    """rgb (H, W, 3) uint8, instance (H, W) uint16 (0 = sky), distance (H, W) float32 metres along the pixel
    ray from the camera centre (inf = sky)."""

    rgb: np.ndarray
    instance: np.ndarray
    distance: np.ndarray


def pixel_rays_cam(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H*W, 3) float32 in the camera frame, row-major over pixels."""
    key = (tuple(np.round(np.asarray(K, np.float64).ravel(), 9)), width, height)
    if key not in _RAY_CACHE:
        _RAY_CACHE[key] = _pixel_rays(np.asarray(K, np.float64), width, height)
    return _RAY_CACHE[key]


_RAY_CACHE: dict = {}


def _pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def render_camera(scenes: list[MeshScene], K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray,
                  mat_rgb: np.ndarray, mat_pattern: np.ndarray, sun: np.ndarray,
                  rng: np.random.Generator) -> CameraRender:
    """Cast all pixel rays of a camera at pose ``T_world_cam`` into ``scenes`` and shade the hits."""
    d_cam = pixel_rays_cam(K, width, height)
    R = T_world_cam[:3, :3].astype(np.float32)
    d_world = np.empty_like(d_cam)
    for r in range(3):  # column form: much faster than (n, 3) @ (3, 3) in numpy
        d_world[:, r] = R[r, 0] * d_cam[:, 0] + R[r, 1] * d_cam[:, 1] + R[r, 2] * d_cam[:, 2]
    origin = np.ascontiguousarray(np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), d_world.shape))
    hits = cast_nearest(scenes, origin, d_world)
    ok = hits.hit
    rgb = np.empty((len(d_world), 3), np.float32)
    rgb[~ok] = sky_colour(d_world[~ok])
    pts = origin[ok] + d_world[ok] * hits.distance[ok, None]
    normals = hits.normal[ok]
    # sun shadows: one occlusion ray towards the sun from every lit hit (offset 2 cm along the normal)
    sun32 = sun.astype(np.float32)
    lit = np.nonzero(normals @ sun32 > 0)[0]
    shadow = np.zeros(len(pts), bool)
    if len(lit):
        o = pts[lit] + 0.02 * normals[lit]
        dirs = np.broadcast_to(sun32, o.shape)
        blocked = np.zeros(len(lit), bool)
        for sc in scenes:
            blocked |= sc.occluded(o, dirs)
        shadow[lit] = blocked
    rgb[ok] = shade_surfaces(pts, normals, hits.material[ok], d_world[ok], mat_rgb, mat_pattern, sun, shadow)
    noise = rng.standard_normal(rgb.shape, dtype=np.float32)
    img = np.clip(rgb * np.float32(255.0) + np.float32(1.5) * noise + np.float32(0.5), 0, 255).astype(np.uint8)
    return CameraRender(img.reshape(height, width, 3), hits.instance.reshape(height, width),
                        hits.distance.reshape(height, width))
