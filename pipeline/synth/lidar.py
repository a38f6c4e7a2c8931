"""A 32-beam spinning LiDAR (HDL-32E-like, as nuScenes' LIDAR_TOP), ray cast from the sensor pose.

Beams: 32 elevations evenly from +10 deg (ring 0) to -30 deg (ring 31); ``N_AZIMUTH`` columns per revolution
(azimuth measured counter-clockwise from the sensor x axis). One keyframe sweep is cast from the sensor pose at
the keyframe timestamp with the moving objects at that time (no rolling-shutter motion within the 50 ms
revolution). Points are written in the LIDAR_TOP sensor frame as float32 (x, y, z, intensity, ring), the
nuScenes ``.pcd.bin`` layout; beams without a return within ``MAX_RANGE`` produce no point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import MeshScene, cast_nearest

N_BEAMS = 32
ELEVATIONS_DEG = np.linspace(10.0, -30.0, N_BEAMS)
N_AZIMUTH = 1084
MAX_RANGE = 80.0


@dataclass
class LidarSweep:
    """points (N, 5) float32 sensor frame; instance (N,) uint16; material (N,) int32;
    range_image (N_BEAMS, N_AZIMUTH) float32 (inf = no return)."""

    points: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    range_image: np.ndarray


def beam_directions() -> tuple[np.ndarray, np.ndarray]:
    """(unit directions (N_BEAMS*N_AZIMUTH, 3) in the sensor frame, ring index (same length,)) ring-major."""
    el = np.radians(ELEVATIONS_DEG)[:, None]
    az = (2 * np.pi * np.arange(N_AZIMUTH) / N_AZIMUTH)[None, :]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1)
    ring = np.repeat(np.arange(N_BEAMS), N_AZIMUTH)
    return d.reshape(-1, 3), ring


def scan(scenes: list[MeshScene], T_world_lidar: np.ndarray, mat_reflectivity: np.ndarray) -> LidarSweep:
    """Cast one revolution; intensity = 255 * reflectivity * (0.25 + 0.75 |cos(incidence)|), rounded."""
    d_lidar, ring = beam_directions()
    d_world = (d_lidar @ T_world_lidar[:3, :3].T).astype(np.float32)
    origin = np.broadcast_to(T_world_lidar[:3, 3], d_world.shape)
    hits = cast_nearest(scenes, origin, d_world)
    dist = np.where(hits.distance <= MAX_RANGE, hits.distance, np.inf).astype(np.float32)
    ok = np.isfinite(dist)
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[ok], d_world[ok]))
    intensity = np.round(255.0 * mat_reflectivity[hits.material[ok]] * (0.25 + 0.75 * cos_inc))
    xyz = d_lidar[ok] * dist[ok, None]
    pts = np.concatenate([xyz, intensity[:, None], ring[ok, None]], axis=1).astype(np.float32)
    return LidarSweep(pts, hits.instance[ok], hits.material[ok], dist.reshape(N_BEAMS, N_AZIMUTH))
