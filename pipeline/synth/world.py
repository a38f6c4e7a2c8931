"""Procedural layout of one synthetic scene: roads, ground regions, scenery, parked and moving objects.

A scene is a curving main road (two lanes, parking strips, optional raised medians) with an optional side road
(T-junction or crossroads) that carries a roadworks zone. Beside each road: kerbed sidewalks, grass verges,
buildings, walls, street lamps, trees, bushes, bins and parked bikes. Cars drive in both lanes, pedestrians walk
on the sidewalks, the ego drives the right-hand lane of the main road.

Coordinates: world x, y in metres, z up, ground at z ~ 0. Curves are parametrised by arc length ``s``; the
lateral offset ``d`` is positive to the left of the curve's heading. The ground is a height field on a
world-aligned raster (``GroundRaster``) shared by the mesh, the shading and the Occ3D labels.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from . import objects as obj
from .constants import LIDARSEG_TO_OCC3D
from .phrases import COLOURS, describe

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
    heading (+ pi when direction < 0). ``t`` is seconds since the scene start.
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


def _make_curve(rng, s_lo, s_hi, start_xy, h0, straight=False) -> Curve:
    s = np.arange(s_lo, s_hi + 1e-9, 0.25)
    if straight:
        heading = np.full_like(s, h0)
    else:
        a1, l1, p1 = rng.uniform(0.0, 0.5), rng.uniform(200, 400), rng.uniform(0, 2 * np.pi)
        a2, l2, p2 = rng.uniform(0.0, 0.15), rng.uniform(80, 150), rng.uniform(0, 2 * np.pi)
        heading = h0 + a1 * np.sin(2 * np.pi * s / l1 + p1) + a2 * np.sin(2 * np.pi * s / l2 + p2)
    ds = np.diff(s)
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate([[0.0], np.cumsum(ds * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(ds * np.sin(mid))])
    i0 = int(np.argmin(np.abs(s)))
    xy = np.stack([x - x[i0], y - y[i0]], axis=1) + np.asarray(start_xy)
    return Curve(s=s, xy=xy, heading=heading)


def _curve_coords(curve: Curve, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) of world points (N, 2) relative to a curve (nearest dense sample, projected on its tangent)."""
    step = 4  # 1 m between KD samples; projecting on the local tangent keeps d exact to ~ curvature * 0.5^2 / 2
    tree = cKDTree(curve.xy[::step])
    _, k = tree.query(pts, workers=1)
    k = k * step
    rel = pts - curve.xy[k]
    h = curve.heading[k]
    s = curve.s[k] + rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    d = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
    return s, d


def _curve_coords_grid(curve: Curve, vx: np.ndarray, vy: np.ndarray, step: int = 4) -> np.ndarray:
    """(s, d) of the grid points (vy x vx, row-major) as ((ny nx), 2): exact on every ``step``-th grid point,
    bilinear in between (s and signed d are smooth near the curve, where the ground classes change)."""
    cx, cy = vx[::step], vy[::step]
    if cx[-1] != vx[-1]:
        cx = np.append(cx, vx[-1])
    if cy[-1] != vy[-1]:
        cy = np.append(cy, vy[-1])
    coarse = np.stack(_curve_coords(curve, np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)), 1)
    coarse = coarse.reshape(len(cy), len(cx), 2)
    fx = np.interp(vx, cx, np.arange(len(cx)))
    fy = np.interp(vy, cy, np.arange(len(cy)))
    coords = np.stack(np.meshgrid(fy, fx, indexing="ij"), 0).reshape(2, -1)
    return np.stack([map_coordinates(coarse[:, :, c], coords, order=1) for c in (0, 1)], 1)


KERB_RAMP = 0.5
"""Width (m) of the slope from the road up to a kerb top: wider than the raster cell, so the height field follows
the curved kerb line smoothly instead of in raster steps."""


def ground_height(sd_main: np.ndarray, sd_side: np.ndarray | None, side_range: tuple[float, float] | None,
                  sidewalk: float, medians: list[tuple[float, float]]) -> np.ndarray:
    """Ground height (N,) float32 of points with (s, d) on both roads: 0 on the road, a KERB_RAMP-wide slope up
    to the sidewalk (0.15 m), a slope down to the verge (0.1 m); raised medians (0.15 m) with a 0.3 m slope."""

    def profile(ad: np.ndarray, half_width: float) -> np.ndarray:
        up = HEIGHT["sidewalk"] * np.clip((ad - half_width) / KERB_RAMP, 0.0, 1.0)
        down = (HEIGHT["sidewalk"] - HEIGHT["terrain"]) * np.clip((ad - half_width - sidewalk) / KERB_RAMP, 0.0, 1.0)
        return up - down

    s, ad = sd_main[:, 0], np.abs(sd_main[:, 1])
    h = profile(ad, MAIN_HALF_WIDTH)
    if sd_side is not None:
        inside = (sd_side[:, 0] >= side_range[0] - 0.01) & (sd_side[:, 0] <= side_range[1] + 0.01)
        h = np.minimum(h, profile(np.where(inside, np.abs(sd_side[:, 1]), np.inf), SIDE_HALF_WIDTH))
    for a, b in medians:
        island = HEIGHT["median"] * np.clip((MEDIAN_HALF - ad) / 0.3, 0.0, 1.0)
        h = np.where((s >= a) & (s <= b), np.maximum(h, island), h)
    return h.astype(np.float32)


def classify_ground(sd_main: np.ndarray, sd_side: np.ndarray | None, side_range: tuple[float, float] | None,
                    sidewalk: float, medians: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """(zone uint8, road index uint8: 0 main / 1 side) of ground points given their (s, d) on both roads (N, 2)."""
    s, d = sd_main[:, 0], sd_main[:, 1]
    ad = np.abs(d)
    zone = np.full(len(s), ZONE_TERRAIN, dtype=np.uint8)
    road = np.zeros(len(s), dtype=np.uint8)
    walk = ad <= MAIN_HALF_WIDTH + sidewalk
    zone[walk] = ZONE_SIDEWALK
    on_main = ad <= MAIN_HALF_WIDTH
    junction = np.zeros(len(s), dtype=bool)
    if sd_side is not None:
        s2, d2 = sd_side[:, 0], sd_side[:, 1]
        inside_side = (s2 >= side_range[0] - 0.01) & (s2 <= side_range[1] + 0.01)
        ad2 = np.where(inside_side, np.abs(d2), np.inf)
        walk2 = (ad2 <= SIDE_HALF_WIDTH + sidewalk) & ~walk
        zone[walk2] = ZONE_SIDEWALK
        road[walk2] = 1
        on_side = ad2 <= SIDE_HALF_WIDTH
        zone[on_side & ~on_main] = ZONE_SIDE_ROAD
        road[on_side & ~on_main] = 1
        junction = on_side & on_main
    zone[on_main] = np.where(ad[on_main] <= LANES_HALF, ZONE_LANES, ZONE_PARKING)
    zone[junction] = ZONE_LANES
    for a, b in medians:
        zone[(ad <= MEDIAN_HALF) & (s >= a) & (s <= b)] = ZONE_MEDIAN
    return zone, road


def _rect_cells(g: GroundRaster, x, y, yaw, l, w, margin=0.0):
    """Raster cells (iy, ix) whose centres lie in the oriented rectangle (l along yaw, w across) + margin."""
    r = 0.5 * np.hypot(l, w) + margin + g.res
    ix0, ix1 = int((x - r - g.x0) / g.res), int((x + r - g.x0) / g.res) + 1
    iy0, iy1 = int((y - r - g.y0) / g.res), int((y + r - g.y0) / g.res) + 1
    ny, nx = g.zone.shape
    if ix0 < 0 or iy0 < 0 or ix1 > nx or iy1 > ny:
        return None
    iy, ix = np.mgrid[iy0:iy1, ix0:ix1]
    cx, cy = g.x0 + (ix + 0.5) * g.res - x, g.y0 + (iy + 0.5) * g.res - y
    u = cx * np.cos(yaw) + cy * np.sin(yaw)
    v = -cx * np.sin(yaw) + cy * np.cos(yaw)
    inside = (np.abs(u) <= l / 2 + margin) & (np.abs(v) <= w / 2 + margin)
    return iy[inside], ix[inside]


def build_world(seed: int, scene_index: int, n_frames: int) -> World:
    """Deterministic layout of scene ``scene_index`` of the world with ``seed`` (``n_frames`` keyframes at 2 Hz)."""
    rng = np.random.default_rng([seed, scene_index, 7])
    duration = (n_frames - 1) * 0.5
    v_ego = float(rng.uniform(4.5, 8.5))
    travel = v_ego * duration + 2.0
    main = _make_curve(rng, -90.0, travel + 90.0, (0.0, 0.0), float(rng.uniform(-np.pi, np.pi)))
    sidewalk = float(rng.uniform(2.5, 3.5))
    side = None
    s_cross = float(rng.uniform(0.3, 0.7) * travel + 8.0)
    if rng.random() < 0.75:
        cx, cy, hc = main.frame(s_cross, 0.0)
        angle = hc + float(rng.choice([-1, 1]) * rng.uniform(np.radians(70), np.radians(110)))
        lo = -60.0 if rng.random() < 0.5 else 0.0
        side = _make_curve(rng, lo, 60.0, (cx, cy), angle, straight=True)
    medians = []
    for _ in range(int(rng.integers(0, 3))):
        a = float(rng.uniform(-30, travel + 20))
        b = a + float(rng.uniform(12, 30))
        if side is None or b < s_cross - 16 or a > s_cross + 16:
            medians.append((a, b))

    # --- ground raster over the ego corridor
    ego_s = np.linspace(-5.0, travel + 5.0, 64)
    ego_xy, _ = main.at(ego_s)
    lo_xy = ego_xy.min(axis=0) - KEEP_RADIUS - 1
    hi_xy = ego_xy.max(axis=0) + KEEP_RADIUS + 1
    nx, ny = (np.ceil((hi_xy - lo_xy) / RASTER_RES)).astype(int)
    x0, y0 = float(lo_xy[0]), float(lo_xy[1])
    gx = x0 + (np.arange(nx) + 0.5) * RASTER_RES
    gy = y0 + (np.arange(ny) + 0.5) * RASTER_RES
    cxy = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    keep = (cKDTree(ego_xy).query(cxy, distance_upper_bound=KEEP_RADIUS, workers=1)[0] < np.inf).reshape(ny, nx)
    vx = x0 + np.arange(nx + 1) * RASTER_RES
    vy = y0 + np.arange(ny + 1) * RASTER_RES
    vxy = np.stack(np.meshgrid(vx, vy), axis=-1).reshape(-1, 2)

    def corner_mean(a: np.ndarray) -> np.ndarray:  # (ny+1)(nx+1) x 2 vertex values -> (ny nx) x 2 cell centres
        a = a.reshape(ny + 1, nx + 1, 2)
        return (0.25 * (a[:-1, :-1] + a[1:, :-1] + a[:-1, 1:] + a[1:, 1:])).reshape(-1, 2)

    v_main = _curve_coords_grid(main, vx, vy)
    v_side = _curve_coords_grid(side, vx, vy) if side is not None else None
    side_range = (float(side.s[0]), float(side.s[-1])) if side is not None else None
    sd = corner_mean(v_main)
    zone, road = classify_ground(sd, corner_mean(v_side) if side is not None else None, side_range, sidewalk,
                                 medians)
    zone = zone.reshape(ny, nx)
    vertex_height = ground_height(v_main, v_side, side_range, sidewalk, medians).reshape(ny + 1, nx + 1)
    s_c, d_c = sd[:, 0].reshape(ny, nx), sd[:, 1].reshape(ny, nx)
    in_median = np.zeros_like(keep)
    for a, b in medians:
        in_median |= (s_c >= a - 1) & (s_c <= b + 1)
    dash = ((np.abs(d_c) < 0.13) & (np.mod(s_c, 6.0) < 3.0) & ~in_median) | (np.abs(np.abs(d_c) - LANES_HALF) < 0.13)
    paint = dash & (zone == ZONE_LANES) | (dash & (zone == ZONE_PARKING))

    mats = obj.MaterialTable()
    instances: list[WorldInstance] = []

    def new_instance(kind, text: tuple[str, str | None] | None = None, **kw) -> WorldInstance:
        """Append an instance; ``text`` = (description, colour name), drawn here when not given."""
        desc, colour = text if text is not None else describe(kind, rng)
        inst = WorldInstance(len(instances) + 1, kind, desc, KIND_LIDARSEG[kind], colour=colour, **kw)
        instances.append(inst)
        return inst

    # ground regions: one instance per (zone kind, road), one per median
    instance_grid = np.zeros((ny, nx), dtype=np.int32)
    road = road.reshape(ny, nx)
    for kind, zones in (("road", (ZONE_LANES, ZONE_PARKING, ZONE_SIDE_ROAD)), ("sidewalk", (ZONE_SIDEWALK,))):
        for r in (0, 1):
            mask = np.isin(zone, zones) & (road == r) & keep
            if mask.any():
                instance_grid[mask] = new_instance(kind).local_id
    mask = (zone == ZONE_TERRAIN) & keep
    instance_grid[mask] = new_instance("terrain").local_id
    for a, b in medians:
        mask = (zone == ZONE_MEDIAN) & (s_c >= a - 0.5) & (s_c <= b + 0.5) & keep
        if mask.any():
            instance_grid[mask] = new_instance("median").local_id
    ground = GroundRaster(x0, y0, RASTER_RES, zone, instance_grid, paint, vertex_height, keep)
    g_rgb = {ZONE_LANES: (72, 72, 76), ZONE_PARKING: (80, 80, 82), ZONE_SIDE_ROAD: (68, 68, 72),
             ZONE_SIDEWALK: (150, 146, 138), ZONE_TERRAIN: (86, 128, 60), ZONE_MEDIAN: (165, 160, 150)}
    g_pat = {ZONE_LANES: obj.PATTERN_ASPHALT, ZONE_PARKING: obj.PATTERN_ASPHALT, ZONE_SIDE_ROAD: obj.PATTERN_ASPHALT,
             ZONE_SIDEWALK: obj.PATTERN_PAVING, ZONE_TERRAIN: obj.PATTERN_GRASS, ZONE_MEDIAN: obj.PATTERN_PAVING}
    ground_materials = {z: mats.add(g_rgb[z], g_pat[z], 0.3 if g_pat[z] != obj.PATTERN_GRASS else 0.45)
                        for z in g_rgb}
    paint_material = mats.add((235, 235, 230), obj.PATTERN_MARKING, 0.95)

    taken = np.zeros((ny, nx), dtype=bool)

    def place(kind, model, x, y, yaw, zones, margin=0.3, text=None, **kw) -> WorldInstance | None:
        """Book the footprint (l x w + margin) if it is free and entirely in ``zones``; then add the instance."""
        w, l, _ = model.wlh
        cells = _rect_cells(ground, x, y, yaw, l, w, margin)
        if cells is None or len(cells[0]) == 0:
            return None
        iy, ix = cells
        if taken[iy, ix].any() or not np.isin(zone[iy, ix], zones).all() or not keep[iy, ix].all():
            return None
        taken[iy, ix] = True
        z0 = float(ground.cell_height(*ground.cell_index(np.array([x, y]))[:2]))
        return new_instance(kind, text, model=model, trajectory=Trajectory(x, y, yaw), z0=z0, **kw)

    def add_thing(kind, s, d, yaw_off, zones, attribute=None, curve=None, margin=0.3):
        curve = curve or main
        desc, colour = describe(kind, rng)
        rgb = COLOURS[colour] if colour else COLOURS["grey"]
        if kind == "bin":
            rgb = {"a green wheelie bin": (40, 110, 60), "a grey rubbish bin": (100, 100, 104),
                   "a blue recycling bin": (40, 70, 160)}[desc]
        model = obj.build_model(kind, rng, mats, rgb)
        if callable(d):
            d = d(model.wlh[0])
        x, y, h = curve.frame(s, d)
        return place(kind, model, x, y, h + yaw_off, zones, margin, text=(desc, colour), attribute=attribute)

    side_sign = 1 if rng.random() < 0.5 else -1
    s_lo, s_hi = -30.0, travel + 30.0
    # --- roadworks zone in a parking strip: cones, barriers, an excavator on the verge or the side road
    s_work = float(rng.uniform(0.2, 0.8) * travel)
    n_cones, n_barriers = int(rng.integers(4, 8)), int(rng.integers(2, 4))
    for attempt in range(8):  # move the zone along the road until it fits (junctions, medians are in the way)
        cones = [add_thing("traffic_cone", s_work + 2.2 * k, side_sign * (LANES_HALF + 0.5), 0.0, (ZONE_PARKING,),
                           margin=0.05) for k in range(n_cones)]
        barriers = [add_thing("barrier", s_work + 2.6 * k - 1.0, side_sign * (MAIN_HALF_WIDTH - 0.7), 0.0,
                              (ZONE_PARKING,), margin=0.05) for k in range(n_barriers)]
        if any(c is not None for c in cones) and any(b is not None for b in barriers):
            break
        s_work = float(rng.uniform(-10.0, travel + 10.0))
    cv = None
    for attempt in range(12):
        if side is not None and attempt < 6:
            cv = add_thing("construction_vehicle", float(rng.uniform(14, 40)) * (1 if side.s[0] >= 0 or attempt % 2
                                                                                   else -1),
                           float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-0.4, 0.4)), (ZONE_SIDE_ROAD,),
                           attribute="vehicle.parked", curve=side)
        else:
            cv = add_thing("construction_vehicle", s_work + float(rng.uniform(-10, 20)),
                           side_sign * (MAIN_HALF_WIDTH + sidewalk + 3.2), float(rng.uniform(-0.5, 0.5)),
                           (ZONE_TERRAIN,), attribute="vehicle.parked")
        if cv is not None:
            break
    # --- parked vehicles in the parking strips
    parked = [("truck", 1), ("trailer", 1), ("motorcycle", int(rng.integers(1, 3))), ("car", int(rng.integers(4, 8)))]
    bus_moving = rng.random() < 0.5
    if not bus_moving:
        parked.insert(0, ("bus", 1))
    for kind, count in parked:
        n_done, tries = 0, 0
        while n_done < count and tries < 80:
            tries += 1
            sgn = 1 if rng.random() < 0.5 else -1
            d = (lambda w, sgn=sgn: sgn * (MAIN_HALF_WIDTH - 0.2 - w / 2))
            attr = "cycle.without_rider" if kind == "motorcycle" else "vehicle.parked"
            if add_thing(kind, float(rng.uniform(s_lo + 10, s_hi - 10)), d, 0.0 if rng.random() < 0.8 else np.pi,
                         (ZONE_PARKING,), attribute=attr, margin=0.1) is not None:
                n_done += 1
    # --- sidewalk furniture: lamps, bins, bikes
    s = s_lo
    while s < s_hi:
        sgn = 1 if int((s - s_lo) / 30) % 2 == 0 else -1
        pm = obj.build_static_model("pole", rng, mats, {"arm_side": -sgn})
        x, y, h = main.frame(s, sgn * (MAIN_HALF_WIDTH + 0.45))
        place("pole", pm, x, y, h, (ZONE_SIDEWALK,), margin=0.05)
        s += float(rng.uniform(22, 34))
    for kind, count in (("bin", int(rng.integers(2, 4))), ("bicycle", int(rng.integers(2, 4)))):
        n_done, tries = 0, 0
        while n_done < count and tries < 40:
            tries += 1
            sgn = 1 if rng.random() < 0.5 else -1
            attr = "cycle.without_rider" if kind == "bicycle" else None
            if add_thing(kind, float(rng.uniform(s_lo, s_hi)), sgn * (MAIN_HALF_WIDTH + sidewalk - 0.6), 0.0,
                         (ZONE_SIDEWALK,), attribute=attr, margin=0.1) is not None:
                n_done += 1
    # --- buildings, walls, trees, bushes on the verges
    facade_rgb = [(150, 70, 55), (200, 200, 195), (120, 140, 165), (170, 160, 140), (130, 130, 128), (215, 205, 180)]
    for sgn in (-1, 1):
        s = s_lo - 10
        while s < s_hi + 10:
            l, w = float(rng.uniform(8, 20)), float(rng.uniform(8, 14))
            dims = {"l": l, "w": w, "h": float(rng.uniform(5, 16)), "rgb": facade_rgb[int(rng.integers(6))]}
            d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(2.5, 7)) + w / 2)
            x, y, h = main.frame(s + l / 2, d)
            if rng.random() < 0.8:
                place("building", obj.build_static_model("building", rng, mats, dims), x, y, h, (ZONE_TERRAIN,), 0.5)
            s += l + float(rng.uniform(3, 12))
        s = s_lo
        while s < s_hi:
            if rng.random() < 0.35:
                l = float(rng.uniform(6, 14))
                dims = {"l": l, "h": float(rng.uniform(0.9, 2.2)), "rgb": [(140, 135, 125), (170, 165, 160),
                                                                          (150, 80, 60)][int(rng.integers(3))]}
                x, y, h = main.frame(s + l / 2, sgn * (MAIN_HALF_WIDTH + sidewalk + 0.6))
                place("wall", obj.build_static_model("wall", rng, mats, dims), x, y, h, (ZONE_TERRAIN,), 0.05)
                s += l
            s += float(rng.uniform(4, 12))
        s = s_lo
        while s < s_hi:
            d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(1.0, 2.0)))
            x, y, h = main.frame(s, d)
            place("tree", obj.build_static_model("tree", rng, mats, {"conifer": rng.random() < 0.3}), x, y,
                  float(rng.uniform(0, 6.28)), (ZONE_TERRAIN, ZONE_SIDEWALK), 0.1)
            s += float(rng.uniform(6, 14))
    for _ in range(int(rng.integers(6, 12))):
        sgn = 1 if rng.random() < 0.5 else -1
        d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(0.8, 8)))
        x, y, h = main.frame(float(rng.uniform(s_lo, s_hi)), d)
        place("bush", obj.build_static_model("bush", rng, mats, {}), x, y, float(rng.uniform(0, 6.28)),
              (ZONE_TERRAIN,), 0.1)
    for _ in range(int(rng.integers(0, 3))):
        if medians:
            a, b = medians[int(rng.integers(len(medians)))]
            x, y, h = main.frame(float(rng.uniform(a + 2, b - 2)), 0.0)
            place("tree", obj.build_static_model("tree", rng, mats, {}), x, y, 0.0, (ZONE_MEDIAN,), 0.0)

    # --- moving traffic and pedestrians (no footprint booking: they share lanes / sidewalks by construction)
    def add_mover(kind, s0, d, speed, direction, attribute, wobble=0.0):
        desc, colour = describe(kind, rng)
        model = obj.build_model(kind, rng, mats, COLOURS[colour] if colour else COLOURS["grey"])
        z0 = HEIGHT["road"] if abs(d) < MAIN_HALF_WIDTH else HEIGHT["sidewalk"]
        traj = Trajectory(curve=main, s0=s0, speed=speed, offset=d, direction=direction, wobble_amp=wobble,
                          wobble_freq=0.7)
        return new_instance(kind, (desc, colour), model=model, trajectory=traj, z0=z0, attribute=attribute)

    add_mover("car", float(rng.uniform(14, 24)), -LANE_OFFSET, v_ego, 1, "vehicle.moving")
    add_mover("car", float(rng.uniform(-22, -13)), -LANE_OFFSET, v_ego, 1, "vehicle.moving")
    # oncoming lane: one common speed (nobody drives through anybody), queue gaps >= 16 m (bus 20 m)
    v_opp = float(rng.uniform(6, 10))
    oncoming = ["car"] * int(rng.integers(2, 5)) + (["bus"] if bus_moving else [])
    rng.shuffle(oncoming)
    s_next = float(rng.uniform(10, 40))
    for kind in oncoming:
        add_mover(kind, s_next, LANE_OFFSET, v_opp, -1, "vehicle.moving")
        s_next += float(rng.uniform(16, 40)) + (8 if kind == "bus" else 0)
    for k in range(int(rng.integers(4, 8))):
        sgn = 1 if rng.random() < 0.5 else -1
        d = sgn * (MAIN_HALF_WIDTH + sidewalk * float(rng.uniform(0.34, 0.45)))  # clear of lamps and bins
        if rng.random() < 0.8:
            add_mover("pedestrian", float(rng.uniform(s_lo, s_hi)), d, float(rng.uniform(0.9, 1.6)),
                      1 if rng.random() < 0.5 else -1, "pedestrian.moving")
        else:
            add_mover("pedestrian", float(rng.uniform(s_lo, s_hi)), d, 0.0, 1, "pedestrian.standing")

    ego = Trajectory(curve=main, s0=0.0, speed=v_ego, offset=-LANE_OFFSET, wobble_amp=0.6, wobble_freq=0.5)
    sun_el, sun_az = float(rng.uniform(np.radians(30), np.radians(65))), float(rng.uniform(0, 2 * np.pi))
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    junction = "a crossroads" if side is not None and side.s[0] < 0 else "a T-junction" if side is not None else None
    description = f"synthetic street, {len(instances)} objects" + (f", {junction} with roadworks" if junction else "")
    return World(scene_index, main, side, ego, ground, instances, mats, ground_materials, paint_material, sun,
                 duration, description, {"v_ego": v_ego, "sidewalk": sidewalk, "medians": medians})
