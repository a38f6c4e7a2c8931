"""The world model of one synthetic scene: roads, ground raster, object instances and their motion.

A scene is a curving main road (two lanes, parking strips, optional raised medians) with an optional side road
(T-junction or crossroads) that carries a roadworks zone. Beside each road: kerbed sidewalks, grass verges,
buildings, walls, street lamps, trees, bushes, bins and parked bikes. Cars drive in both lanes, pedestrians walk
on the sidewalks, the ego drives the right-hand lane of the main road. :func:`~langocc.pipeline.synth.layout.build_world`
draws a scene; :mod:`~langocc.pipeline.synth.ground` holds the ground geometry.

Coordinates: world x, y in metres, z up, ground at z ~ 0. Curves are parametrised by arc length ``s``; the
lateral offset ``d`` is positive to the left of the curve's heading. The ground is a height field on a
world-aligned raster (``GroundRaster``) shared by the mesh, the shading and the Occ3D labels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import objects as obj
from .constants import LIDARSEG_TO_OCC3D

RASTER_RES = 0.25
"""Ground raster cell size (m)."""
KEEP_RADIUS = 60.0
"""Ground cells farther than this from the ego path are not meshed (they are never inside the Occ3D grid)."""

LANE_OFFSET = 1.9  # lane centre |d| of the main road (m)
LANES_HALF = 3.6  # |d| where the lanes end and the parking strips begin
MAIN_HALF_WIDTH = 6.4  # kerb |d| of the main road
SIDE_HALF_WIDTH = 3.8
MEDIAN_HALF = 0.6
HEIGHT = {"road": 0.0, "median": 0.15, "sidewalk": 0.15, "terrain": 0.1}

# ground zones (GroundRaster.zone)
ZONE_NONE, ZONE_LANES, ZONE_PARKING, ZONE_SIDEWALK, ZONE_TERRAIN, ZONE_SIDE_ROAD, ZONE_MEDIAN = range(7)
ZONE_CLASS = np.array([17, 11, 11, 13, 14, 11, 12], dtype=np.uint8)
"""Occ3D class of each zone (17 = no ground)."""

KIND_LIDARSEG = {
    "car": 17, "truck": 23, "bus": 16, "trailer": 22, "construction_vehicle": 18, "motorcycle": 21, "bicycle": 14,
    "pedestrian": 2, "traffic_cone": 12, "barrier": 9, "bin": 11, "road": 24, "median": 25, "sidewalk": 26,
    "terrain": 27, "building": 28, "wall": 28, "pole": 28, "tree": 30, "bush": 30,
}
"""nuScenes lidarseg index of every object kind (its Occ3D class follows from LIDARSEG_TO_OCC3D)."""
ANNOTATED_KINDS = {"car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle", "pedestrian",
                   "traffic_cone", "barrier", "bin"}
"""Kinds that get nuScenes instance / sample_annotation records (the nuScenes 'things')."""


@dataclass
class Curve:
    """Planar curve sampled densely in arc length: points (N, 2), headings (N,), s (N,)."""

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """((..., 2) positions, (...,) headings) at arc lengths ``s`` (linear interpolation, clamped)."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        return np.stack([x, y], axis=-1), h

    def frame(self, s: float, d: float) -> tuple[float, float, float]:
        """World (x, y, heading) of the point at arc length s, lateral offset d (left positive)."""
        p, h = self.at(s)
        return float(p[0] - d * np.sin(h)), float(p[1] + d * np.cos(h)), float(h)


@dataclass
class Trajectory:
    """Planar pose of an object over time: static (x, y, yaw) or driving along a curve.

    Along a curve: s(t) = s0 + direction * (speed t + wobble_amp sin(wobble_freq t)), lateral offset d, yaw =
    heading (+ pi when direction < 0). ``t`` is seconds from the scene start.
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    curve: Curve | None = None
    s0: float = 0.0
    speed: float = 0.0
    offset: float = 0.0
    direction: int = 1
    wobble_amp: float = 0.0
    wobble_freq: float = 0.0

    @property
    def moving(self) -> bool:
        return self.curve is not None and self.speed > 0

    def pose(self, t: float) -> tuple[float, float, float]:
        if self.curve is None:
            return self.x, self.y, self.yaw
        s = self.s0 + self.direction * (self.speed * t + self.wobble_amp * np.sin(self.wobble_freq * t))
        x, y, h = self.curve.frame(s, self.offset)
        return x, y, h + (np.pi if self.direction < 0 else 0.0)


@dataclass
class WorldInstance:
    """One object or ground region of a scene (``local_id`` is 1-based within the scene)."""

    local_id: int
    kind: str
    description: str
    lidarseg_index: int
    model: obj.ObjectModel | None = None  # None for ground regions
    trajectory: Trajectory | None = None
    z0: float = 0.0
    attribute: str | None = None
    colour: str | None = None  # colour word of the description (the rendered body colour), if any

    @property
    def occ3d_class(self) -> int:
        return LIDARSEG_TO_OCC3D[self.lidarseg_index]

    @property
    def annotated(self) -> bool:
        return self.kind in ANNOTATED_KINDS

    @property
    def moving(self) -> bool:
        return self.trajectory is not None and self.trajectory.moving

    def T_world_obj(self, t: float) -> np.ndarray:
        x, y, yaw = self.trajectory.pose(t)
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = (x, y, self.z0)
        return T


@dataclass
class GroundRaster:
    """World-aligned ground raster. Cell (iy, ix) spans x0 + ix res .. +res, y0 + iy res .. +res.

    zone (ny, nx) uint8 (ZONE_*), instance (ny, nx) int32 local instance id (0 = none), paint (ny, nx) bool lane
    markings, vertex_height (ny+1, nx+1) float32 height of the cell corners, keep (ny, nx) bool meshed cells.
    """

    x0: float
    y0: float
    res: float
    zone: np.ndarray
    instance: np.ndarray
    paint: np.ndarray
    vertex_height: np.ndarray
    keep: np.ndarray

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(iy, ix, inside) of world points (..., 2); indices clipped, ``inside`` False outside the raster."""
        ix = np.floor((xy[..., 0] - self.x0) / self.res).astype(np.int64)
        iy = np.floor((xy[..., 1] - self.y0) / self.res).astype(np.int64)
        ny, nx = self.zone.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return np.clip(iy, 0, ny - 1), np.clip(ix, 0, nx - 1), inside

    def cell_height(self, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        """Mean height of the four corners of cells (iy, ix)."""
        v = self.vertex_height
        return 0.25 * (v[iy, ix] + v[iy + 1, ix] + v[iy, ix + 1] + v[iy + 1, ix + 1])

    def ground_at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(occ3d class uint8 (17 where no meshed ground), height, local instance id) at world points (..., 2)."""
        iy, ix, inside = self.cell_index(xy)
        ok = inside & self.keep[iy, ix]
        cls = np.where(ok, ZONE_CLASS[self.zone[iy, ix]], 17).astype(np.uint8)
        return cls, self.cell_height(iy, ix), np.where(ok, self.instance[iy, ix], 0)


@dataclass
class World:
    """Everything static or scripted about one scene; sensors sample it at given times."""

    scene_index: int
    main: Curve
    side: Curve | None
    ego: Trajectory
    ground: GroundRaster
    instances: list[WorldInstance]
    materials: obj.MaterialTable
    ground_materials: dict[int, int]  # zone -> material id
    paint_material: int
    sun_direction: np.ndarray  # (3,) unit vector towards the sun
    duration_s: float
    description: str = ""
    meta: dict = field(default_factory=dict)

    def objects(self) -> list[WorldInstance]:
        return [inst for inst in self.instances if inst.model is not None]
