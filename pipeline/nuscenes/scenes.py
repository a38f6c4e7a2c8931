"""Resolve one nuScenes scene into a time-ordered plan of keyframes and sensor samples (no file IO).

A :class:`ScenePlan` is everything ingest needs to write a scene: per keyframe the sample token, index and
timestamp, and per camera / LiDAR sample_data its file, timestamp, ego pose and calibration (nuScenes units:
metres, quaternions w, x, y, z, microseconds). Cameras and LIDAR_TOP are planned; radars are not ingested.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Optional

from langocc.errors import DataError
from langocc.pipeline.nuscenes.tables import NuScenesTables
from langocc.pipeline.records import CAMERA_NAMES, LIDAR_NAME

INGESTED_MODALITIES = ("camera", "lidar")


@dataclass
class SensorSample:
    """One sample_data row with its pose and calibration resolved."""

    channel: str
    modality: str  # "camera" | "lidar"
    sample_data_token: str
    sample_token: str
    timestamp_us: int
    filename: str  # relative to the dataroot
    is_key_frame: bool
    width: int
    height: int
    ego_translation: list[float]
    ego_rotation_wxyz: list[float]
    sensor_translation: list[float]
    sensor_rotation_wxyz: list[float]
    camera_intrinsic: Optional[list[list[float]]]  # 3x3 for cameras


@dataclass
class KeyframePlan:
    sample_token: str
    index: int
    timestamp_us: int
    sensors: dict[str, SensorSample]  # channel -> keyframe sample_data (cameras in CAMERA_NAMES order, then LiDAR)


@dataclass
class ScenePlan:
    scene_token: str
    scene_name: str
    description: str
    log_token: str
    location: str
    order: int  # position of the scene in scene.json
    keyframes: list[KeyframePlan]
    sweeps: list[SensorSample] = field(default_factory=list)  # non-keyframe sample_data, time-ordered


class SceneIndex:
    """Indexes of the tables that :func:`plan_scene` needs, built once for many scenes."""

    def __init__(self, tables: NuScenesTables):
        self.tables = tables
        self.sample_data_by_sample: dict[str, list[dict]] = defaultdict(list)
        for sd in tables.rows("sample_data"):
            self.sample_data_by_sample[sd["sample_token"]].append(sd)
        self.scene_order = {row["token"]: i for i, row in enumerate(tables.rows("scene"))}

    def sensor_sample(self, sd: dict) -> Optional[SensorSample]:
        t = self.tables
        cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"])
        sensor = t.get("sensor", cs["sensor_token"])
        if sensor.get("modality") not in INGESTED_MODALITIES:
            return None
        if sensor["modality"] == "lidar" and sensor["channel"] != LIDAR_NAME:
            return None
        ego = t.get("ego_pose", sd["ego_pose_token"])
        K = cs.get("camera_intrinsic") or None
        if sensor["modality"] == "camera" and (K is None or len(K) != 3 or any(len(r) != 3 for r in K)):
            raise DataError(
                f"calibrated_sensor {cs['token']} of camera {sensor['channel']} has no 3x3 camera_intrinsic "
                f"({t.table_path('calibrated_sensor')})"
            )
        return SensorSample(
            channel=sensor["channel"],
            modality=sensor["modality"],
            sample_data_token=sd["token"],
            sample_token=sd["sample_token"],
            timestamp_us=int(sd["timestamp"]),
            filename=sd["filename"],
            is_key_frame=bool(sd["is_key_frame"]),
            width=int(sd.get("width") or 0),
            height=int(sd.get("height") or 0),
            ego_translation=[float(v) for v in ego["translation"]],
            ego_rotation_wxyz=[float(v) for v in ego["rotation"]],
            sensor_translation=[float(v) for v in cs["translation"]],
            sensor_rotation_wxyz=[float(v) for v in cs["rotation"]],
            camera_intrinsic=[[float(v) for v in r] for r in K] if sensor["modality"] == "camera" else None,
        )


def plan_scene(index: SceneIndex, scene: dict, sweeps: bool = False) -> ScenePlan:
    """Walk a scene's samples from first_sample_token along ``next`` and resolve their sample_data.

    Raises DataError when the chain breaks (a sample of another scene, a loop, a count that differs from
    nbr_samples, timestamps not increasing) or a keyframe lacks a channel another keyframe of the scene has.
    """
    t = index.tables
    sample_path = t.table_path("sample")
    log_row = t.get("log", scene["log_token"])
    keyframes: list[KeyframePlan] = []
    sweep_samples: list[SensorSample] = []
    seen: set[str] = set()
    token = scene["first_sample_token"]
    while token:
        if token in seen:
            raise DataError(f"sample chain of scene {scene['name']} loops at sample {token} ({sample_path})")
        seen.add(token)
        sample = t.get("sample", token)
        if sample["scene_token"] != scene["token"]:
            raise DataError(
                f"sample {token} in the chain of scene {scene['name']} belongs to scene {sample['scene_token']} ({sample_path})"
            )
        if keyframes and int(sample["timestamp"]) <= keyframes[-1].timestamp_us:
            raise DataError(f"sample {token} of scene {scene['name']}: timestamp not after the previous sample ({sample_path})")
        sensors: dict[str, SensorSample] = {}
        for sd in index.sample_data_by_sample.get(token, []):
            s = index.sensor_sample(sd)
            if s is None:
                continue
            if s.is_key_frame:
                if s.channel in sensors:
                    raise DataError(f"sample {token} has two keyframe sample_data for {s.channel} ({t.table_path('sample_data')})")
                sensors[s.channel] = s
            elif sweeps:
                sweep_samples.append(s)
        order = [c for c in CAMERA_NAMES if c in sensors] + sorted(c for c in sensors if c not in CAMERA_NAMES)
        keyframes.append(
            KeyframePlan(
                sample_token=token,
                index=len(keyframes),
                timestamp_us=int(sample["timestamp"]),
                sensors={c: sensors[c] for c in order},
            )
        )
        if token == scene["last_sample_token"]:
            break
        token = sample["next"]
    if not keyframes or keyframes[-1].sample_token != scene["last_sample_token"]:
        raise DataError(f"sample chain of scene {scene['name']} does not end at last_sample_token {scene['last_sample_token']}")
    n_expected = scene.get("nbr_samples")
    if n_expected is not None and int(n_expected) != len(keyframes):
        raise DataError(
            f"scene {scene['name']} ({t.table_path('scene')}): nbr_samples={n_expected} but its sample chain has {len(keyframes)}"
        )
    channels = set().union(*(kf.sensors.keys() for kf in keyframes))
    for kf in keyframes:
        missing = channels - set(kf.sensors)
        if missing:
            raise DataError(f"sample {kf.sample_token} of scene {scene['name']} has no keyframe sample_data for {sorted(missing)}")
    sweep_samples.sort(key=lambda s: (s.timestamp_us, s.channel))
    return ScenePlan(
        scene_token=scene["token"],
        scene_name=scene["name"],
        description=scene.get("description", ""),
        log_token=scene["log_token"],
        location=log_row.get("location", ""),
        order=index.scene_order[scene["token"]],
        keyframes=keyframes,
        sweeps=sweep_samples,
    )
