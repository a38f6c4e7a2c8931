"""Cross-check the whole chain (synth -> ingest -> reader) geometrically with the synthetic instance images.

For every keyframe and camera, using only what the MCAP reader returns:

* LiDAR points: ``p_cam = inv(T_world_ego(t_cam) T_ego_cam) T_world_ego(t_lidar) T_ego_lidar p_lidar``, projected
  with K; a point agrees when the instance id at its pixel (nearest pixel centre) equals the point's own id.
* GT voxels: occupied (class < 17), ``mask_camera`` = 1 and on the surface (a free or out-of-grid 6-neighbour);
  centres ``min + (idx + 0.5) 0.4`` in ego(t_lidar) mapped the same way. A voxel agrees at its centre when the
  Occ3D class of the instance at the centre's pixel equals the voxel's class; it agrees within its footprint
  when any of 27 points spread over the voxel (offsets -0.15, 0, 0.15 m per axis) lands on a pixel of its class.

Counted: points with an instance id > 0 and voxels whose centre projects in front of the camera (z > 1 m) and
inside the image. Disagreement comes from occlusion (a point / voxel seen by the LiDAR or another camera but
hidden in this one), object motion between the LiDAR and camera timestamps, and pixel / voxel discretisation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from langocc.geometry import invert_transform, project_points, transform_points
from langocc.pipeline.mcap_reader import list_scenes, open_scene

GRID_MIN = np.array([-40.0, -40.0, -1.0])
VOXEL = 0.4
THING_CLASSES = range(1, 11)  # Occ3D barrier .. truck
_OFFSETS = np.stack(np.meshgrid(*[np.array([-0.15, 0.0, 0.15])] * 3, indexing="ij"), -1).reshape(-1, 3)
_CENTRE = 13  # index of the (0, 0, 0) offset


@dataclass
class Agreement:
    counts: dict[str, list[int]] = field(default_factory=dict)  # name -> [agree, total]

    def add(self, name: str, agree: np.ndarray) -> None:
        c = self.counts.setdefault(name, [0, 0])
        c[0] += int(agree.sum())
        c[1] += int(agree.size)

    def fraction(self, name: str) -> float:
        a, n = self.counts[name]
        return a / n if n else float("nan")

    def total(self, name: str) -> int:
        return self.counts[name][1]

    def summary(self) -> str:
        return ", ".join(f"{k}: {self.fraction(k):.3f} of {self.total(k)}" for k in sorted(self.counts))


def surface_voxels(semantics: np.ndarray, mask_camera: np.ndarray) -> np.ndarray:
    """(M, 3) indices of occupied, camera-visible voxels with at least one free or out-of-grid 6-neighbour."""
    occupied = semantics < 17
    free = np.pad(~occupied, 1, constant_values=True)
    exposed = np.zeros_like(occupied)
    for axis in range(3):
        for step in (1, -1):
            exposed |= np.roll(free, step, axis=axis)[1:-1, 1:-1, 1:-1]
    return np.argwhere(occupied & exposed & (mask_camera > 0))


def _pixels(K, T_cam_world, points_world, width, height):
    uv, z = project_points(K, transform_points(T_cam_world, points_world))
    u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    ok = (z > 1.0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return u, v, ok


def measure(mcap_dir: str, swap_cameras: bool = False) -> Agreement:
    """Agreement fractions over all scenes; ``swap_cameras`` uses the next camera's extrinsics (a wrong chain)."""
    out = Agreement()
    for path in list_scenes(mcap_dir):
        with open_scene(path) as scene:
            assert scene.info.instances, f"{path} has no instance table"
            max_id = max(int(r["id"]) for r in scene.info.instances)
            class_of = np.full(max(max_id + 1, 65536), -1, dtype=np.int64)  # instance id -> Occ3D class (-1: none)
            for r in scene.info.instances:
                class_of[int(r["id"])] = int(r["occ3d_class"])
            for kf in scene.keyframes():
                lid = kf.lidar
                points_world = transform_points(lid.T_world_ego @ lid.T_ego_lidar, lid.points[:, :3].astype(np.float64))
                point_ids = lid.instance_ids.astype(np.int64)
                point_class = class_of[point_ids]
                idx = surface_voxels(kf.occ.semantics, kf.occ.mask_camera)
                voxel_class = kf.occ.semantics[tuple(idx.T)].astype(np.int64)
                centres_ego = GRID_MIN + (idx + 0.5) * VOXEL
                spread_world = transform_points(lid.T_world_ego, (centres_ego[:, None, :] + _OFFSETS[None]).reshape(-1, 3))
                cams = list(kf.cameras.values())
                for ci, cam in enumerate(cams):
                    ids = cv2.imdecode(np.frombuffer(cam.instance_png, np.uint8), cv2.IMREAD_UNCHANGED)
                    assert ids.dtype == np.uint16 and ids.shape == (cam.height, cam.width), (ids.dtype, ids.shape)
                    T_ego_cam = cams[(ci + 1) % len(cams)].T_ego_cam if swap_cameras else cam.T_ego_cam
                    T_cam_world = invert_transform(cam.T_world_ego @ T_ego_cam)
                    # LiDAR points
                    u, v, ok = _pixels(cam.K, T_cam_world, points_world, cam.width, cam.height)
                    ok &= point_ids > 0
                    agree = ids[v[ok], u[ok]] == point_ids[ok]
                    out.add("points", agree)
                    out.add("points_things", agree[np.isin(point_class[ok], THING_CLASSES)])
                    # voxels
                    u, v, ok = _pixels(cam.K, T_cam_world, spread_world, cam.width, cam.height)
                    pix_class = np.full(u.shape, -1)
                    pix_class[ok] = class_of[ids[v[ok], u[ok]]]
                    pix_class = pix_class.reshape(-1, len(_OFFSETS))
                    seen = ok.reshape(-1, len(_OFFSETS))[:, _CENTRE]
                    hit = pix_class == voxel_class[:, None]
                    things = np.isin(voxel_class[seen], THING_CLASSES)
                    out.add("voxels_centre", hit[seen, _CENTRE])
                    out.add("voxels_footprint", hit[seen].any(axis=1))
                    out.add("voxels_things_centre", hit[seen, _CENTRE][things])
                    out.add("voxels_things_footprint", hit[seen].any(axis=1)[things])
    return out
