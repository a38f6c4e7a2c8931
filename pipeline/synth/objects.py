"""Object models of the synthetic world as unions of primitive parts (boxes, cylinders, ellipsoids, cones).

Every object lives in its own frame ``obj``: origin on the ground at the footprint centre, x forward, y left, z up.
A :class:`Part` is a primitive centred at its local origin and placed by ``T_obj_part``; parts carry a material
index (colour + procedural pattern, see :mod:`.shading`). The same parts are meshed for ray casting
(:mod:`.meshes`) and tested analytically for Occ3D voxel labels (:mod:`.occ3d_labels`), so images, LiDAR and
voxels describe one geometry.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Procedural surface patterns (see shading.shade_surfaces).
PATTERN_PLAIN, PATTERN_ASPHALT, PATTERN_PAVING, PATTERN_GRASS, PATTERN_FACADE, PATTERN_FOLIAGE = 0, 1, 2, 3, 4, 5
PATTERN_BARK, PATTERN_GLASS, PATTERN_RUBBER, PATTERN_CONE, PATTERN_STRIPES, PATTERN_METAL, PATTERN_MARKING = (
    6, 7, 8, 9, 10, 11, 12)


@dataclass
class Material:
    """Surface appearance: base sRGB colour (0..255), pattern code, LiDAR reflectivity (0..1)."""

    rgb: tuple[float, float, float]
    pattern: int
    reflectivity: float


class MaterialTable:
    """Materials of one scene, indexed by int (the per-triangle material id)."""

    def __init__(self) -> None:
        self.materials: list[Material] = []

    def add(self, rgb, pattern: int, reflectivity: float) -> int:
        self.materials.append(Material(tuple(float(c) for c in rgb), int(pattern), float(reflectivity)))
        return len(self.materials) - 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (M, 3) float32 in 0..1, pattern (M,) int32, reflectivity (M,) float32)."""
        rgb = np.array([m.rgb for m in self.materials], dtype=np.float32) / 255.0
        pattern = np.array([m.pattern for m in self.materials], dtype=np.int32)
        refl = np.array([m.reflectivity for m in self.materials], dtype=np.float32)
        return rgb, pattern, refl


@dataclass
class Part:
    """One primitive: ``kind`` in {box, cylinder, ellipsoid, cone}; ``size`` = full extents (x, y, z) in its frame.

    cylinder / cone: axis = local z, diameter = size[0] (cone: base diameter at z = -h/2, apex at +h/2).
    """

    kind: str
    size: np.ndarray
    T_obj_part: np.ndarray
    material: int
    voxelize: bool = True


def _T(x=0.0, y=0.0, z=0.0, yaw=0.0, roll=0.0, pitch=0.0) -> np.ndarray:
    """T = Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = (x, y, z)
    return T


def _box(sx, sy, sz, x, y, z0, mat, yaw=0.0, pitch=0.0, voxelize=True) -> Part:
    """Box of extents (sx, sy, sz) whose bottom face is at height z0 (before pitch)."""
    return Part("box", np.array([sx, sy, sz]), _T(x, y, z0 + sz / 2, yaw=yaw, pitch=pitch), mat, voxelize)


def _wheels(length, width, radius, tyre, mat, n_axles=2, voxelize=True) -> list[Part]:
    xs = np.linspace(0.36 * length, -0.36 * length, n_axles)
    parts = []
    for x in xs:
        for side in (-1, 1):
            parts.append(Part("cylinder", np.array([2 * radius, 2 * radius, tyre]),
                              _T(x, side * (width / 2 - tyre / 2 + 0.03), radius, roll=np.pi / 2), mat, voxelize))
    return parts


@dataclass
class ObjectModel:
    """Parts plus the annotation box (w, l, h) of one object, in its frame."""

    parts: list[Part] = field(default_factory=list)
    wlh: tuple[float, float, float] = (1.0, 1.0, 1.0)


def build_model(kind: str, rng: np.random.Generator, mats: MaterialTable, rgb) -> ObjectModel:
    """Procedural model of ``kind`` with body colour ``rgb``; sizes are drawn from ``rng``."""
    if kind not in _MODELS:
        raise ValueError(f"unknown object kind {kind!r}")
    rubber = mats.add((25, 25, 28), PATTERN_RUBBER, 0.1)
    glass = mats.add((40, 55, 75), PATTERN_GLASS, 0.2)
    body = mats.add(rgb, PATTERN_PLAIN, 0.6)
    u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
    return _MODELS[kind](u, rng, mats, body, glass, rubber)


def _model_car(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    l, w, h = u(3.9, 4.8), u(1.7, 1.95), u(1.4, 1.65)
    parts = [_box(l, w, 0.62, 0, 0, 0.3, body),
             _box(0.55 * l, 0.92 * w, h - 0.92, -0.06 * l, 0, 0.92, glass),
             _box(0.5 * l, 0.94 * w, 0.06, -0.06 * l, 0, h - 0.03, body, voxelize=False)]
    parts += _wheels(l, w, 0.32, 0.24, rubber)
    return ObjectModel(parts, (w, l, h))


def _model_truck(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    l, w, h = u(6.5, 9.0), u(2.3, 2.5), u(2.9, 3.5)
    cab = 1.9
    parts = [_box(cab, w, h - 0.6, l / 2 - cab / 2, 0, 0.6, body),
             _box(0.5, 0.9 * w, 0.8, l / 2 - 0.23, 0, h - 1.4, glass, voxelize=False),
             _box(l - cab - 0.2, w, h - 0.9, -cab / 2 - 0.1, 0, 0.9, mats.add((220, 220, 215), PATTERN_METAL, 0.7))]
    parts += _wheels(l, w, 0.48, 0.35, rubber, n_axles=3)
    return ObjectModel(parts, (w, l, h))


def _model_bus(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    l, w, h = u(10.5, 12.5), u(2.45, 2.55), u(3.0, 3.3)
    parts = [_box(l, w, h - 0.35, 0, 0, 0.35, body),
             _box(l * 0.96, w + 0.02, 0.9, 0, 0, 1.45, glass, voxelize=False)]
    parts += _wheels(l, w, 0.5, 0.3, rubber)
    return ObjectModel(parts, (w, l, h))


def _model_trailer(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    l, w, h = u(5.0, 8.0), u(2.2, 2.5), u(2.4, 3.2)
    parts = [_box(l - 1.2, w, h - 0.8, -0.6, 0, 0.8, body),
             _box(1.4, 0.12, 0.12, l / 2 - 0.7, 0, 0.55, mats.add((60, 60, 60), PATTERN_METAL, 0.5))]
    parts += _wheels(l - 1.2, w, 0.4, 0.3, rubber, n_axles=2)
    for p in parts[2:]:
        p.T_obj_part = p.T_obj_part.copy()
        p.T_obj_part[0, 3] -= 0.6
    return ObjectModel(parts, (w, l, h))


def _model_construction_vehicle(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    yellow = mats.add((222, 180, 30), PATTERN_PLAIN, 0.6)
    l, w = u(6.0, 7.5), u(2.6, 3.0)
    parts = [_box(l * 0.7, 0.7, 0.9, 0, w / 2 - 0.35, 0.0, rubber),
             _box(l * 0.7, 0.7, 0.9, 0, -w / 2 + 0.35, 0.0, rubber),
             _box(l * 0.6, w * 0.9, 1.0, -0.3, 0, 0.9, yellow),
             _box(1.4, 1.2, 1.3, -0.1, -0.4, 1.9, glass),
             _box(3.2, 0.5, 0.5, 0.25 * l + 0.6, 0.3, 2.2, yellow, pitch=0.6),
             _box(0.9, 1.1, 0.8, 0.5 * l - 0.2, 0.3, 0.2, mats.add((90, 90, 90), PATTERN_METAL, 0.5))]
    return ObjectModel(parts, (w, l, 3.4))


def _model_motorcycle(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    l = u(1.9, 2.2)
    parts = [Part("cylinder", np.array([0.62, 0.62, 0.14]), _T(x, 0, 0.31, roll=np.pi / 2), rubber)
             for x in (0.7, -0.7)]
    parts += [_box(1.2, 0.35, 0.45, 0, 0, 0.45, body), _box(0.6, 0.3, 0.12, -0.3, 0, 0.9, rubber),
              _box(0.1, 0.7, 0.08, 0.55, 0, 1.05, mats.add((150, 150, 150), PATTERN_METAL, 0.6))]
    return ObjectModel(parts, (0.8, l, 1.2))


def _model_bicycle(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    metal = body
    parts = [Part("cylinder", np.array([0.68, 0.68, 0.06]), _T(x, 0, 0.34, roll=np.pi / 2), rubber)
             for x in (0.53, -0.53)]
    parts += [_box(1.0, 0.05, 0.06, 0, 0, 0.62, metal), _box(0.06, 0.05, 0.5, -0.2, 0, 0.36, metal),
              _box(0.05, 0.55, 0.05, 0.45, 0, 1.0, metal), _box(0.25, 0.12, 0.06, -0.25, 0, 0.92, rubber)]
    return ObjectModel(parts, (0.6, 1.75, 1.1))


def _model_pedestrian(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    h = u(1.55, 1.9)
    skin = mats.add((205, 160, 130), PATTERN_PLAIN, 0.4)
    trousers = mats.add((50, 50, 70), PATTERN_PLAIN, 0.3)
    leg = 0.47 * h
    parts = [_box(0.16, 0.14, leg, 0, 0.1, 0, trousers), _box(0.16, 0.14, leg, 0, -0.1, 0, trousers),
             _box(0.26, 0.44, 0.36 * h, 0, 0, leg, body),
             Part("ellipsoid", np.array([0.2, 0.18, 0.24]), _T(0, 0, h - 0.12), skin)]
    return ObjectModel(parts, (0.6, 0.6, h))


def _model_traffic_cone(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    orange = mats.add((235, 110, 20), PATTERN_CONE, 0.9)
    h = u(0.6, 0.8)
    parts = [_box(0.4, 0.4, 0.04, 0, 0, 0, orange), Part("cone", np.array([0.3, 0.3, h]), _T(0, 0, h / 2), orange)]
    return ObjectModel(parts, (0.4, 0.4, h))


def _model_barrier(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    concrete = rng.random() < 0.5
    mat = (mats.add((175, 172, 165), PATTERN_PLAIN, 0.5) if concrete
           else mats.add((200, 30, 30), PATTERN_STRIPES, 0.8))
    l = u(1.8, 2.6)
    parts = [_box(l, 0.6, 0.3, 0, 0, 0, mat), _box(l, 0.25, 0.6, 0, 0, 0.3, mat)]
    return ObjectModel(parts, (0.6, l, 0.9))


def _model_bin(u, rng, mats: MaterialTable, body: int, glass: int, rubber: int) -> ObjectModel:
    parts = [_box(0.6, 0.7, 0.95, 0, 0, 0, body), _box(0.66, 0.76, 0.06, 0, 0, 0.95, body)]
    return ObjectModel(parts, (0.76, 0.66, 1.01))


_MODELS = {
    "car": _model_car,
    "truck": _model_truck,
    "bus": _model_bus,
    "trailer": _model_trailer,
    "construction_vehicle": _model_construction_vehicle,
    "motorcycle": _model_motorcycle,
    "bicycle": _model_bicycle,
    "pedestrian": _model_pedestrian,
    "traffic_cone": _model_traffic_cone,
    "barrier": _model_barrier,
    "bin": _model_bin,
}
"""Object kind -> model builder ``(u, rng, mats, body, glass, rubber)`` (``u(a, b)``: a uniform draw; the three
material ids are added first, in that order)."""


def build_static_model(kind: str, rng: np.random.Generator, mats: MaterialTable, dims: dict) -> ObjectModel:
    """Models of the static scenery (building, wall, pole, tree, bush); ``dims`` fixes footprint sizes."""
    u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
    if kind == "building":
        l, w, h = dims["l"], dims["w"], dims["h"]
        facade = mats.add(dims["rgb"], PATTERN_FACADE, 0.5)
        roof = mats.add((80, 80, 85), PATTERN_PLAIN, 0.4)
        parts = [_box(l, w, h, 0, 0, 0, facade), _box(l * 0.98, w * 0.98, 0.4, 0, 0, h, roof)]
        return ObjectModel(parts, (w, l, h + 0.4))
    if kind == "wall":
        l, h = dims["l"], dims["h"]
        mat = mats.add(dims["rgb"], PATTERN_PAVING, 0.5)
        return ObjectModel([_box(l, 0.3, h, 0, 0, 0, mat)], (0.3, l, h))
    if kind == "pole":
        h = u(5.0, 8.0)
        metal = mats.add((70, 72, 78), PATTERN_METAL, 0.6)
        parts = [Part("cylinder", np.array([0.22, 0.22, h]), _T(0, 0, h / 2), metal),
                 _box(0.1, 1.6, 0.1, 0, 0.8 * dims.get("arm_side", 1.0), h - 0.3, metal),
                 _box(0.35, 0.6, 0.18, 0, 1.45 * dims.get("arm_side", 1.0), h - 0.45,
                      mats.add((235, 230, 200), PATTERN_PLAIN, 0.9))]
        return ObjectModel(parts, (0.3, 0.3, h))
    if kind == "tree":
        bark = mats.add((90, 65, 45), PATTERN_BARK, 0.4)
        leaves = mats.add((int(rng.integers(40, 80)), int(rng.integers(100, 140)), int(rng.integers(30, 60))),
                          PATTERN_FOLIAGE, 0.5)
        trunk_h, r = u(2.0, 3.5), u(1.6, 3.0)
        parts = [Part("cylinder", np.array([0.4, 0.4, trunk_h + 0.5]), _T(0, 0, (trunk_h + 0.5) / 2), bark)]
        if dims.get("conifer"):
            parts.append(Part("cone", np.array([2 * r, 2 * r, 2.6 * r]), _T(0, 0, trunk_h + 1.3 * r), leaves))
            top = trunk_h + 2.6 * r
        else:
            parts.append(Part("ellipsoid", np.array([2 * r, 2 * r, 1.6 * r]), _T(0, 0, trunk_h + 0.8 * r), leaves))
            top = trunk_h + 1.6 * r
        return ObjectModel(parts, (2 * r, 2 * r, top))
    if kind == "bush":
        leaves = mats.add((50, int(rng.integers(95, 130)), 40), PATTERN_FOLIAGE, 0.5)
        a, b, c = u(1.0, 2.6), u(0.9, 1.8), u(0.8, 1.5)
        return ObjectModel([Part("ellipsoid", np.array([a, b, c]), _T(0, 0, c / 2 - 0.05), leaves)], (b, a, c))
    raise ValueError(f"unknown static kind {kind!r}")
