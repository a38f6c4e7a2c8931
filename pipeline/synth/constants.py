"""Fixed tables of the formats the synthetic world writes: Occ3D classes, nuScenes lidarseg categories, sensors.

All values are facts of the public nuScenes / nuScenes-lidarseg / Occ3D-nuScenes formats
(see ``docs/synthetic-world.md``); the six camera calibrations and the LIDAR_TOP extrinsics are the published
values of one nuScenes log, shipped as ``nuscenes_calibration.json`` beside this module.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

OCC3D_CLASSES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation",
)
"""Occ3D-nuScenes semantic classes 0..16 (index = label value)."""
OCC3D_FREE = 17
"""Occ3D label of free space."""

LIDARSEG_CATEGORIES = (
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck", "flat.driveable_surface",
    "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade", "static.other", "static.vegetation", "vehicle.ego",
)
"""nuScenes-lidarseg category names by their ``index`` (value in ``*_lidarseg.bin``)."""

LIDARSEG_TO_OCC3D = (
    0, 0, 7, 7, 7, 0, 7, 0, 0, 1, 0, 0, 8, 0, 2, 3, 3, 4, 5, 0, 0, 6, 9, 10, 11, 12, 13, 14, 15, 0, 16, 0,
)
"""The lidarseg challenge's 32 -> 16 mapping (Occ3D uses the same classes), indexed by lidarseg index."""

LIDARSEG_DESCRIPTIONS = {
    "flat.driveable_surface": "All paved or unpaved surfaces that a car can drive on with no concern of traffic rules.",
    "flat.other": "All other forms of horizontal ground-level structures that do not belong to any of "
                  "driveable_surface, curb, sidewalk and terrain. Includes elevated parts of traffic islands, "
                  "delimiters, rail tracks, stairs with at most 3 steps and larger bodies of water.",
    "flat.sidewalk": "Sidewalk, pedestrian walkways, bike paths, etc. Part of the ground designated for pedestrians or "
                     "cyclists.",
    "flat.terrain": "Natural horizontal surfaces such as ground level horizontal vegetation (< 20 cm tall), grass, "
                    "rolling hills, soil, sand and gravel.",
    "static.manmade": "Includes man-made structures but not limited to: buildings, walls, guard rails, fences, poles, "
                      "drainages, hydrants, flags, banners, street signs, electric circuit boxes, traffic lights, "
                      "parking meters and stairs with more than 3 steps.",
    "static.vegetation": "Any vegetation in the frame that is higher than the ground, including bushes, plants, "
                         "potted plants, trees, etc. Only tall grass (> 20cm) is part of this, ground level grass is "
                         "part of flat.terrain.",
}
"""Descriptions written into category.json for the categories whose wording matters to a reader."""

CAMERA_NAMES = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
LIDAR_NAME = "LIDAR_TOP"

CAMERA_OFFSETS_US = {
    "CAM_FRONT_LEFT": -45_000, "CAM_FRONT": -37_000, "CAM_FRONT_RIGHT": -29_000,
    "CAM_BACK_RIGHT": -21_000, "CAM_BACK": -12_000, "CAM_BACK_LEFT": -4_000,
}
"""Camera timestamp minus the LiDAR keyframe timestamp. In nuScenes each camera is triggered when the spinning
LIDAR_TOP (20 Hz, clockwise seen from above) sweeps across the camera's field of view, so the six cameras of one
sample lie within one 50 ms revolution before the LiDAR timestamp, in the order FRONT_LEFT, FRONT, FRONT_RIGHT,
BACK_RIGHT, BACK, BACK_LEFT (values of this table are typical of the dataset; a small per-sample jitter is added)."""

FULL_WIDTH, FULL_HEIGHT = 1600, 900
"""nuScenes camera image size at scale 1."""

VISIBILITY_LEVELS = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
"""nuScenes visibility table (token, level, description)."""

ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
"""nuScenes attribute table (name, description)."""


@lru_cache(maxsize=None)
def nuscenes_calibration() -> dict:
    """The published calibrated_sensor values of one nuScenes log (intrinsics at 1600x900, fx = fy)."""
    text = resources.files(__package__).joinpath("nuscenes_calibration.json").read_text()
    return json.loads(text)
