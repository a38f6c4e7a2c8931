"""Helpers for the synth tests: the tiny world's tables, loaded once."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from langocc.geometry import make_transform

VERSION = "v1.0-synth"


class TinyWorld:
    """Read-only view of a synthetic dataroot through its nuScenes tables (poses and calibration from the
    tables only, as a downstream user would read them)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.t = {p.stem: json.loads(p.read_text()) for p in (self.root / VERSION).glob("*.json")}
        self.by_token = {name: {r["token"]: r for r in recs} for name, recs in self.t.items()}
        self.sensor_channel = {r["token"]: r["channel"] for r in self.t["sensor"]}
        self.instances = {r["id"]: r for r in json.loads((self.root / "synthetic/instances.json").read_text())
                          ["instances"]}

    def sample_data(self, sample_token: str) -> dict[str, dict]:
        out = {}
        for sd in self.t["sample_data"]:
            if sd["sample_token"] == sample_token:
                cs = self.by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]
                out[self.sensor_channel[cs["sensor_token"]]] = sd
        return out

    def T_world_ego(self, sd: dict) -> np.ndarray:
        ep = self.by_token["ego_pose"][sd["ego_pose_token"]]
        return make_transform(ep["translation"], ep["rotation"])

    def T_ego_sensor(self, sd: dict) -> np.ndarray:
        cs = self.by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]
        return make_transform(cs["translation"], cs["rotation"])

    def K(self, sd: dict) -> np.ndarray:
        return np.array(self.by_token["calibrated_sensor"][sd["calibrated_sensor_token"]]["camera_intrinsic"])

    def stem(self, sd: dict) -> str:
        return Path(sd["filename"]).name.split(".", 1)[0]

    def lidar(self, sd: dict):
        """(points (N, 5) float32, instance ids (N,) uint16, lidarseg (N,) uint8)."""
        pts = np.fromfile(self.root / sd["filename"], dtype=np.float32).reshape(-1, 5)
        inst = np.fromfile(self.root / "synthetic/instances/LIDAR_TOP" / (self.stem(sd) + ".bin"), dtype=np.uint16)
        seg = np.fromfile(self.root / f"lidarseg/{VERSION}/{sd['token']}_lidarseg.bin", dtype=np.uint8)
        return pts, inst, seg

    def instance_image(self, sd: dict, channel: str) -> np.ndarray:
        import cv2

        return cv2.imread(str(self.root / "synthetic/instances" / channel / (self.stem(sd) + ".png")),
                          cv2.IMREAD_UNCHANGED)

    def T_world_cam(self, sd: dict) -> np.ndarray:
        return self.T_world_ego(sd) @ self.T_ego_sensor(sd)

    def T_world_lidar(self, sd: dict) -> np.ndarray:
        return self.T_world_ego(sd) @ self.T_ego_sensor(sd)

    def scene_of_sample(self, sample_token: str) -> dict:
        return self.by_token["scene"][self.by_token["sample"][sample_token]["scene_token"]]


@pytest.fixture(scope="session")
def tiny_world(tiny_dataroot) -> TinyWorld:
    return TinyWorld(tiny_dataroot)
