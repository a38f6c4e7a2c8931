"""Procedural layout of one synthetic scene (:func:`build_world`), drawn in fixed steps from one seeded generator.

Steps, in draw order: the roads (a curving main road, an optional straight side road forming a T-junction or a
crossroads, raised medians), the ground raster and its regions, a roadworks zone (cones, barriers, an excavator),
parked vehicles, sidewalk furniture (lamps, bins, bikes), the verges (buildings, walls, trees, bushes), then the
moving traffic, pedestrians, the ego path and the sun. A footprint is booked on the ground raster before a static
object is placed, so static objects never overlap; moving ones share lanes and sidewalks by construction.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from langocc.pipeline.formats.phrases import COLOURS, describe

from . import objects as obj
from .ground import ground_layout, make_curve, rect_cells
from .world import (
    HEIGHT,
    KIND_LIDARSEG,
    LANE_OFFSET,
    LANES_HALF,
    MAIN_HALF_WIDTH,
    RASTER_RES,
    ZONE_LANES,
    ZONE_MEDIAN,
    ZONE_PARKING,
    ZONE_SIDE_ROAD,
    ZONE_SIDEWALK,
    ZONE_TERRAIN,
    Curve,
    GroundRaster,
    Trajectory,
    World,
    WorldInstance,
)

GROUND_LOOKS = {
    ZONE_LANES: ((72, 72, 76), obj.PATTERN_ASPHALT), ZONE_PARKING: ((80, 80, 82), obj.PATTERN_ASPHALT),
    ZONE_SIDE_ROAD: ((68, 68, 72), obj.PATTERN_ASPHALT), ZONE_SIDEWALK: ((150, 146, 138), obj.PATTERN_PAVING),
    ZONE_TERRAIN: ((86, 128, 60), obj.PATTERN_GRASS), ZONE_MEDIAN: ((165, 160, 150), obj.PATTERN_PAVING),
}
"""Ground zone -> (sRGB, surface pattern) of its material."""
FACADE_RGB = [(150, 70, 55), (200, 200, 195), (120, 140, 165), (170, 160, 140), (130, 130, 128), (215, 205, 180)]
WALL_RGB = [(140, 135, 125), (170, 165, 160), (150, 80, 60)]
BIN_RGB = {"a green wheelie bin": (40, 110, 60), "a grey rubbish bin": (100, 100, 104),
           "a blue recycling bin": (40, 70, 160)}


@dataclass
class Roads:
    """The roads of a scene: ego speed and travel (m), the main and side curves, sidewalk width, medians (s ranges)."""

    v_ego: float
    travel: float
    main: Curve
    side: Curve | None
    s_cross: float
    sidewalk: float
    medians: list[tuple[float, float]]


def draw_roads(rng: np.random.Generator, duration: float) -> Roads:
    """The main road, an optional side road crossing it at ``s_cross`` (75 %), and 0-2 raised medians away from
    the junction."""
    v_ego = float(rng.uniform(4.5, 8.5))
    travel = v_ego * duration + 2.0
    main = make_curve(rng, -90.0, travel + 90.0, (0.0, 0.0), float(rng.uniform(-np.pi, np.pi)))
    sidewalk = float(rng.uniform(2.5, 3.5))
    side = None
    s_cross = float(rng.uniform(0.3, 0.7) * travel + 8.0)
    if rng.random() < 0.75:
        cx, cy, hc = main.frame(s_cross, 0.0)
        angle = hc + float(rng.choice([-1, 1]) * rng.uniform(np.radians(70), np.radians(110)))
        lo = -60.0 if rng.random() < 0.5 else 0.0
        side = make_curve(rng, lo, 60.0, (cx, cy), angle, straight=True)
    medians = []
    for _ in range(int(rng.integers(0, 3))):
        a = float(rng.uniform(-30, travel + 20))
        b = a + float(rng.uniform(12, 30))
        if side is None or b < s_cross - 16 or a > s_cross + 16:
            medians.append((a, b))
    return Roads(v_ego, travel, main, side, s_cross, sidewalk, medians)


class _SceneLayout:
    """The instances and materials of one scene in the making (the steps of :func:`build_world`)."""

    def __init__(self, rng: np.random.Generator, roads: Roads):
        self.rng = rng
        self.roads = roads
        self.mats = obj.MaterialTable()
        self.instances: list[WorldInstance] = []
        self.s_lo, self.s_hi = -30.0, roads.travel + 30.0

    def new_instance(self, kind, text: tuple[str, str | None] | None = None, **kw) -> WorldInstance:
        """Append an instance; ``text`` = (description, colour name), drawn here when not given."""
        desc, colour = text if text is not None else describe(kind, self.rng)
        inst = WorldInstance(len(self.instances) + 1, kind, desc, KIND_LIDARSEG[kind], colour=colour, **kw)
        self.instances.append(inst)
        return inst

    # ------------------------------------------------------------ ground
    def add_ground(self) -> None:
        """The ground raster with one instance per (zone kind, road) and per median, and the ground materials."""
        r = self.roads
        g = ground_layout(r.main, r.side, r.travel, r.sidewalk, r.medians)
        zone, road, keep = g.zone, g.road, g.keep
        instance_grid = np.zeros(zone.shape, dtype=np.int32)
        for kind, zones in (("road", (ZONE_LANES, ZONE_PARKING, ZONE_SIDE_ROAD)), ("sidewalk", (ZONE_SIDEWALK,))):
            for side_road in (0, 1):
                mask = np.isin(zone, zones) & (road == side_road) & keep
                if mask.any():
                    instance_grid[mask] = self.new_instance(kind).local_id
        mask = (zone == ZONE_TERRAIN) & keep
        instance_grid[mask] = self.new_instance("terrain").local_id
        for a, b in r.medians:
            mask = (zone == ZONE_MEDIAN) & (g.s_main >= a - 0.5) & (g.s_main <= b + 0.5) & keep
            if mask.any():
                instance_grid[mask] = self.new_instance("median").local_id
        self.ground = GroundRaster(g.x0, g.y0, RASTER_RES, zone, instance_grid, g.paint, g.vertex_height, keep)
        self.ground_materials = {z: self.mats.add(rgb, pat, 0.3 if pat != obj.PATTERN_GRASS else 0.45)
                                 for z, (rgb, pat) in GROUND_LOOKS.items()}
        self.paint_material = self.mats.add((235, 235, 230), obj.PATTERN_MARKING, 0.95)
        self.taken = np.zeros(zone.shape, dtype=bool)

    def place(self, kind, model, x, y, yaw, zones, margin=0.3, text=None, **kw) -> WorldInstance | None:
        """Book the footprint (l x w + margin) if it is free and entirely in ``zones``; then add the instance."""
        ground = self.ground
        w, l, _ = model.wlh
        cells = rect_cells(ground, x, y, yaw, l, w, margin)
        if cells is None or len(cells[0]) == 0:
            return None
        iy, ix = cells
        if self.taken[iy, ix].any() or not np.isin(ground.zone[iy, ix], zones).all() or not ground.keep[iy, ix].all():
            return None
        self.taken[iy, ix] = True
        z0 = float(ground.cell_height(*ground.cell_index(np.array([x, y]))[:2]))
        return self.new_instance(kind, text, model=model, trajectory=Trajectory(x, y, yaw), z0=z0, **kw)

    def add_thing(self, kind, s, d, yaw_off, zones, attribute=None, curve=None, margin=0.3):
        """Draw an annotated object of ``kind`` and place it at (s, d) of ``curve`` (default: the main road);
        ``d`` may be a function of the model's width."""
        rng = self.rng
        curve = curve or self.roads.main
        desc, colour = describe(kind, rng)
        rgb = COLOURS[colour] if colour else COLOURS["grey"]
        if kind == "bin":
            rgb = BIN_RGB[desc]
        model = obj.build_model(kind, rng, self.mats, rgb)
        if callable(d):
            d = d(model.wlh[0])
        x, y, h = curve.frame(s, d)
        return self.place(kind, model, x, y, h + yaw_off, zones, margin, text=(desc, colour), attribute=attribute)

    # ------------------------------------------------------------ static objects
    def add_roadworks(self) -> None:
        """Cones and barriers in a parking strip (moved along the road until they fit), an excavator on the side
        road or the verge."""
        rng, r = self.rng, self.roads
        side_sign = self.side_sign = 1 if rng.random() < 0.5 else -1
        s_work = float(rng.uniform(0.2, 0.8) * r.travel)
        n_cones, n_barriers = int(rng.integers(4, 8)), int(rng.integers(2, 4))
        for _ in range(8):  # junctions and medians may be in the way
            cones = [self.add_thing("traffic_cone", s_work + 2.2 * k, side_sign * (LANES_HALF + 0.5), 0.0,
                                    (ZONE_PARKING,), margin=0.05) for k in range(n_cones)]
            barriers = [self.add_thing("barrier", s_work + 2.6 * k - 1.0, side_sign * (MAIN_HALF_WIDTH - 0.7), 0.0,
                                       (ZONE_PARKING,), margin=0.05) for k in range(n_barriers)]
            if any(c is not None for c in cones) and any(b is not None for b in barriers):
                break
            s_work = float(rng.uniform(-10.0, r.travel + 10.0))
        side = r.side
        for attempt in range(12):
            if side is not None and attempt < 6:
                cv = self.add_thing("construction_vehicle",
                                    float(rng.uniform(14, 40)) * (1 if side.s[0] >= 0 or attempt % 2 else -1),
                                    float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-0.4, 0.4)), (ZONE_SIDE_ROAD,),
                                    attribute="vehicle.parked", curve=side)
            else:
                cv = self.add_thing("construction_vehicle", s_work + float(rng.uniform(-10, 20)),
                                    side_sign * (MAIN_HALF_WIDTH + r.sidewalk + 3.2), float(rng.uniform(-0.5, 0.5)),
                                    (ZONE_TERRAIN,), attribute="vehicle.parked")
            if cv is not None:
                break

    def add_parked_vehicles(self) -> None:
        """Trucks, trailers, motorbikes, cars (and the bus, when it does not drive) in the parking strips."""
        rng = self.rng
        parked = [("truck", 1), ("trailer", 1), ("motorcycle", int(rng.integers(1, 3))),
                  ("car", int(rng.integers(4, 8)))]
        self.bus_moving = rng.random() < 0.5
        if not self.bus_moving:
            parked.insert(0, ("bus", 1))
        for kind, count in parked:
            n_done, tries = 0, 0
            while n_done < count and tries < 80:
                tries += 1
                sgn = 1 if rng.random() < 0.5 else -1
                d = (lambda w, sgn=sgn: sgn * (MAIN_HALF_WIDTH - 0.2 - w / 2))
                attr = "cycle.without_rider" if kind == "motorcycle" else "vehicle.parked"
                if self.add_thing(kind, float(rng.uniform(self.s_lo + 10, self.s_hi - 10)), d,
                                  0.0 if rng.random() < 0.8 else np.pi, (ZONE_PARKING,), attribute=attr,
                                  margin=0.1) is not None:
                    n_done += 1

    def add_sidewalk_furniture(self) -> None:
        """Street lamps alternating sides every 22-34 m, then bins and parked bikes."""
        rng, main, sidewalk = self.rng, self.roads.main, self.roads.sidewalk
        s = self.s_lo
        while s < self.s_hi:
            sgn = 1 if int((s - self.s_lo) / 30) % 2 == 0 else -1
            pm = obj.build_static_model("pole", rng, self.mats, {"arm_side": -sgn})
            x, y, h = main.frame(s, sgn * (MAIN_HALF_WIDTH + 0.45))
            self.place("pole", pm, x, y, h, (ZONE_SIDEWALK,), margin=0.05)
            s += float(rng.uniform(22, 34))
        for kind, count in (("bin", int(rng.integers(2, 4))), ("bicycle", int(rng.integers(2, 4)))):
            n_done, tries = 0, 0
            while n_done < count and tries < 40:
                tries += 1
                sgn = 1 if rng.random() < 0.5 else -1
                attr = "cycle.without_rider" if kind == "bicycle" else None
                if self.add_thing(kind, float(rng.uniform(self.s_lo, self.s_hi)),
                                  sgn * (MAIN_HALF_WIDTH + sidewalk - 0.6), 0.0, (ZONE_SIDEWALK,), attribute=attr,
                                  margin=0.1) is not None:
                    n_done += 1

    def add_verges(self) -> None:
        """Per side: buildings, walls and trees along the road; then bushes, and trees on the medians."""
        rng, main, sidewalk = self.rng, self.roads.main, self.roads.sidewalk
        for sgn in (-1, 1):
            self._add_buildings(sgn)
            self._add_walls(sgn)
            s = self.s_lo
            while s < self.s_hi:
                d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(1.0, 2.0)))
                x, y, h = main.frame(s, d)
                tree = obj.build_static_model("tree", rng, self.mats, {"conifer": rng.random() < 0.3})
                self.place("tree", tree, x, y, float(rng.uniform(0, 6.28)), (ZONE_TERRAIN, ZONE_SIDEWALK), 0.1)
                s += float(rng.uniform(6, 14))
        for _ in range(int(rng.integers(6, 12))):
            sgn = 1 if rng.random() < 0.5 else -1
            d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(0.8, 8)))
            x, y, h = main.frame(float(rng.uniform(self.s_lo, self.s_hi)), d)
            self.place("bush", obj.build_static_model("bush", rng, self.mats, {}), x, y, float(rng.uniform(0, 6.28)),
                       (ZONE_TERRAIN,), 0.1)
        medians = self.roads.medians
        for _ in range(int(rng.integers(0, 3))):
            if medians:
                a, b = medians[int(rng.integers(len(medians)))]
                x, y, h = main.frame(float(rng.uniform(a + 2, b - 2)), 0.0)
                self.place("tree", obj.build_static_model("tree", rng, self.mats, {}), x, y, 0.0, (ZONE_MEDIAN,), 0.0)

    def _add_buildings(self, sgn: int) -> None:
        """A row of buildings (80 % of the slots filled) set back 2.5-7 m behind the sidewalk on side ``sgn``."""
        rng, main, sidewalk = self.rng, self.roads.main, self.roads.sidewalk
        s = self.s_lo - 10
        while s < self.s_hi + 10:
            l, w = float(rng.uniform(8, 20)), float(rng.uniform(8, 14))
            dims = {"l": l, "w": w, "h": float(rng.uniform(5, 16)), "rgb": FACADE_RGB[int(rng.integers(6))]}
            d = sgn * (MAIN_HALF_WIDTH + sidewalk + float(rng.uniform(2.5, 7)) + w / 2)
            x, y, h = main.frame(s + l / 2, d)
            if rng.random() < 0.8:
                self.place("building", obj.build_static_model("building", rng, self.mats, dims), x, y, h,
                           (ZONE_TERRAIN,), 0.5)
            s += l + float(rng.uniform(3, 12))

    def _add_walls(self, sgn: int) -> None:
        """Low walls just behind the sidewalk on side ``sgn`` (35 % of the 4-12 m steps start one)."""
        rng, main, sidewalk = self.rng, self.roads.main, self.roads.sidewalk
        s = self.s_lo
        while s < self.s_hi:
            if rng.random() < 0.35:
                l = float(rng.uniform(6, 14))
                dims = {"l": l, "h": float(rng.uniform(0.9, 2.2)), "rgb": WALL_RGB[int(rng.integers(3))]}
                x, y, h = main.frame(s + l / 2, sgn * (MAIN_HALF_WIDTH + sidewalk + 0.6))
                self.place("wall", obj.build_static_model("wall", rng, self.mats, dims), x, y, h, (ZONE_TERRAIN,), 0.05)
                s += l
            s += float(rng.uniform(4, 12))

    # ------------------------------------------------------------ moving objects
    def add_mover(self, kind, s0, d, speed, direction, attribute, wobble=0.0) -> WorldInstance:
        """An object driving or walking along the main road at lateral offset ``d`` (no footprint booking)."""
        rng = self.rng
        desc, colour = describe(kind, rng)
        model = obj.build_model(kind, rng, self.mats, COLOURS[colour] if colour else COLOURS["grey"])
        z0 = HEIGHT["road"] if abs(d) < MAIN_HALF_WIDTH else HEIGHT["sidewalk"]
        traj = Trajectory(curve=self.roads.main, s0=s0, speed=speed, offset=d, direction=direction, wobble_amp=wobble,
                          wobble_freq=0.7)
        return self.new_instance(kind, (desc, colour), model=model, trajectory=traj, z0=z0, attribute=attribute)

    def add_traffic(self) -> None:
        """Two cars in the ego lane at the ego's speed (ahead, behind), an oncoming queue, pedestrians."""
        rng, v_ego, sidewalk = self.rng, self.roads.v_ego, self.roads.sidewalk
        self.add_mover("car", float(rng.uniform(14, 24)), -LANE_OFFSET, v_ego, 1, "vehicle.moving")
        self.add_mover("car", float(rng.uniform(-22, -13)), -LANE_OFFSET, v_ego, 1, "vehicle.moving")
        # oncoming lane: one common speed (nobody drives through anybody), queue gaps >= 16 m (bus 20 m)
        v_opp = float(rng.uniform(6, 10))
        oncoming = ["car"] * int(rng.integers(2, 5)) + (["bus"] if self.bus_moving else [])
        rng.shuffle(oncoming)
        s_next = float(rng.uniform(10, 40))
        for kind in oncoming:
            self.add_mover(kind, s_next, LANE_OFFSET, v_opp, -1, "vehicle.moving")
            s_next += float(rng.uniform(16, 40)) + (8 if kind == "bus" else 0)
        for _ in range(int(rng.integers(4, 8))):
            sgn = 1 if rng.random() < 0.5 else -1
            d = sgn * (MAIN_HALF_WIDTH + sidewalk * float(rng.uniform(0.34, 0.45)))  # clear of lamps and bins
            if rng.random() < 0.8:
                self.add_mover("pedestrian", float(rng.uniform(self.s_lo, self.s_hi)), d, float(rng.uniform(0.9, 1.6)),
                               1 if rng.random() < 0.5 else -1, "pedestrian.moving")
            else:
                self.add_mover("pedestrian", float(rng.uniform(self.s_lo, self.s_hi)), d, 0.0, 1, "pedestrian.standing")

    def world(self, scene_index: int, duration: float) -> World:
        """The finished world: the ego path in the right-hand lane, the sun, the scene description."""
        rng, r = self.rng, self.roads
        ego = Trajectory(curve=r.main, s0=0.0, speed=r.v_ego, offset=-LANE_OFFSET, wobble_amp=0.6, wobble_freq=0.5)
        sun_el, sun_az = float(rng.uniform(np.radians(30), np.radians(65))), float(rng.uniform(0, 2 * np.pi))
        sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
        side = r.side
        junction = None if side is None else "a crossroads" if side.s[0] < 0 else "a T-junction"
        description = f"synthetic street, {len(self.instances)} objects"
        if junction:
            description += f", {junction} with roadworks"
        return World(scene_index, r.main, side, ego, self.ground, self.instances, self.mats, self.ground_materials,
                     self.paint_material, sun, duration, description,
                     {"v_ego": r.v_ego, "sidewalk": r.sidewalk, "medians": r.medians})


def build_world(seed: int, scene_index: int, n_frames: int) -> World:
    """Deterministic layout of scene ``scene_index`` of the world with ``seed`` (``n_frames`` keyframes at 2 Hz)."""
    rng = np.random.default_rng([seed, scene_index, 7])
    duration = (n_frames - 1) * 0.5
    scene = _SceneLayout(rng, draw_roads(rng, duration))
    scene.add_ground()
    scene.add_roadworks()
    scene.add_parked_vehicles()
    scene.add_sidewalk_furniture()
    scene.add_verges()
    scene.add_traffic()
    return scene.world(scene_index, duration)
