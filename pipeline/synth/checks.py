"""Consistency measurements of a written synthetic dataroot, read back through its nuScenes tables only.

:func:`instance_agreement` projects every LiDAR point and every occupied, camera-observed GT voxel centre into the
six cameras with the tables' calibration and ego poses (each camera at its own timestamp) and reports how often
the instance image agrees: same instance id for points, an instance of the same Occ3D class for voxels.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from langocc.geometry import make_transform, transform_points

from .constants import CAMERA_NAMES, LIDAR_NAME
from .occ3d_labels import voxel_centres


class DatarootView:
    """Minimal read-only access to a synthetic dataroot's tables and files."""

    def __init__(self, root: Path, version: str = "v1.0-synth"):
        self.root = Path(root)
        self.version = version
        self.t = {p.stem: json.loads(p.read_text()) for p in (self.root / version).glob("*.json")}
        self.by_token = {name: {r["token"]: r for r in recs} for name, recs in self.t.items()}
        channel = {r["token"]: r["channel"] for r in self.t["sensor"]}
        self.channel_of_cs = {r["token"]: channel[r["sensor_token"]] for r in self.t["calibrated_sensor"]}
        self.sd_by_sample: dict[str, dict[str, dict]] = {}
        for sd in self.t["sample_data"]:
            self.sd_by_sample.setdefault(sd["sample_token"], {})[self.channel_of_cs[sd["calibrated_sensor_token"]]] = sd
        table = json.loads((self.root / "synthetic/instances.json").read_text())["instances"]
        self.instances = {r["id"]: r for r in table}

    def keyframes(self):
        """(scene record, sample token) in scene and time order."""
        for scene in self.t["scene"]:
            tok = scene["first_sample_token"]
            while tok:
                yield scene, tok
                tok = self.by_token["sample"][tok]["next"]

    def T_world_ego(self, sd: dict) -> np.ndarray:
        ep = self.by_token["ego_pose"][sd["ego_pose_token"]]
        return make_transform(ep["translation"], ep["rotation"])

    def T_ego_sensor(self, sd: dict) -> np.ndarray:
        cs = self.by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]
        return make_transform(cs["translation"], cs["rotation"])

    def K(self, sd: dict) -> np.ndarray:
        return np.array(self.by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]["camera_intrinsic"])

    @staticmethod
    def stem(sd: dict) -> str:
        return Path(sd["filename"]).name.split(".", 1)[0]

    def lidar(self, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        pts = np.fromfile(self.root / sd["filename"], dtype=np.float32).reshape(-1, 5)
        inst = np.fromfile(self.root / "synthetic/instances" / LIDAR_NAME / (self.stem(sd) + ".bin"), np.uint16)
        return pts, inst

    def instance_image(self, sd: dict) -> np.ndarray:
        ch = self.channel_of_cs[sd["calibrated_sensor_token"]]
        return cv2.imread(str(self.root / "synthetic/instances" / ch / (self.stem(sd) + ".png")), cv2.IMREAD_UNCHANGED)


def project_to_pixels(K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray, width: int, height: int):
    """(u, v, ok): nearest pixel (column, row) of world points (N, 3); ok = depth > 0.5 m and inside the image."""
    p = (points_world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * p[:, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * p[:, 1] / z + K[1, 2])
    ok = (z > 0.5) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return np.where(ok, u, 0).astype(np.int64), np.where(ok, v, 0).astype(np.int64), ok


def instance_agreement(root: Path, version: str = "v1.0-synth") -> dict:
    """Agreement fractions of LiDAR points / GT voxels with the instance images (see module docstring)."""
    view = DatarootView(root, version)
    cls_of = np.full(65536, -1, np.int64)
    for iid, rec in view.instances.items():
        cls_of[iid] = rec["occ3d_class"]
    centres = voxel_centres().reshape(-1, 3)
    n = {"pts": 0, "pts_ok": 0, "vox": 0, "vox_ok": 0}
    for scene, tok in view.keyframes():
        sds = view.sd_by_sample[tok]
        lidar = sds[LIDAR_NAME]
        pts, inst = view.lidar(lidar)
        pw = transform_points(view.T_world_ego(lidar) @ view.T_ego_sensor(lidar), pts[:, :3].astype(np.float64))
        with np.load(view.root / f"gts/{scene['name']}/{tok}/labels.npz") as gt:
            sem = gt["semantics"].reshape(-1)
            keep = (sem != 17) & (gt["mask_camera"].reshape(-1) > 0)
        vw = transform_points(view.T_world_ego(lidar), centres[keep])
        vcls = sem[keep]
        for ch in CAMERA_NAMES:
            sd = sds[ch]
            img = view.instance_image(sd)
            T_world_cam = view.T_world_ego(sd) @ view.T_ego_sensor(sd)
            u, v, ok = project_to_pixels(view.K(sd), T_world_cam, pw, sd["width"], sd["height"])
            n["pts"] += int(ok.sum())
            n["pts_ok"] += int((img[v[ok], u[ok]] == inst[ok]).sum())
            u, v, ok = project_to_pixels(view.K(sd), T_world_cam, vw, sd["width"], sd["height"])
            n["vox"] += int(ok.sum())
            n["vox_ok"] += int((cls_of[img[v[ok], u[ok]]] == vcls[ok]).sum())
    return {"lidar_points": n["pts_ok"] / max(n["pts"], 1), "gt_voxels": n["vox_ok"] / max(n["vox"], 1),
            "n_point_projections": n["pts"], "n_voxel_projections": n["vox"]}
