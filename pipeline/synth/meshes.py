"""Triangle meshes of a scene: the ground height field plus every object's primitive parts (trimesh primitives).

Each triangle carries the global instance id (uint16) and material id (int32) of its surface, so a ray hit
(Embree's primID) directly gives the instance, class and appearance of what a pixel or LiDAR beam sees.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

from .world import World, WorldInstance


@dataclass
class TriangleSoup:
    """Triangles (T, 3, 3) float32 in world coordinates with per-triangle instance (uint16) and material (int32)."""

    triangles: np.ndarray
    instance: np.ndarray
    material: np.ndarray

    @staticmethod
    def concat(parts: list["TriangleSoup"]) -> "TriangleSoup":
        parts = [p for p in parts if len(p.triangles)]
        if not parts:
            return TriangleSoup(np.zeros((0, 3, 3), np.float32), np.zeros(0, np.uint16), np.zeros(0, np.int32))
        return TriangleSoup(np.concatenate([p.triangles for p in parts]), np.concatenate([p.instance for p in parts]),
                            np.concatenate([p.material for p in parts]))


@lru_cache(maxsize=None)
def unit_primitive(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3)) of a primitive with unit extents centred at the origin."""
    if kind == "box":
        m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=14)
    elif kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    elif kind == "cone":
        m = trimesh.creation.cone(radius=0.5, height=1.0, sections=14)
        m.apply_translation((0.0, 0.0, -0.5))
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def instance_triangles(inst: WorldInstance, T_world_obj: np.ndarray, global_id: int) -> TriangleSoup:
    """World-space triangles of one object's parts at pose ``T_world_obj``."""
    tris, mats = [], []
    for part in inst.model.parts:
        v, f = unit_primitive(part.kind)
        T = T_world_obj @ part.T_obj_part
        vw = (v * part.size) @ T[:3, :3].T + T[:3, 3]
        tris.append(vw[f])
        mats.append(np.full(len(f), part.material, np.int32))
    tri = np.concatenate(tris).astype(np.float32)
    return TriangleSoup(tri, np.full(len(tri), global_id, np.uint16), np.concatenate(mats))


def ground_triangles(world: World, id_offset: int) -> TriangleSoup:
    """The ground height field as triangles, cells merged into row runs.

    A cell is flat when its four corner heights are equal. Along each raster row, consecutive flat cells with
    the same zone, paint and instance become one quad (two triangles); every sloped cell (a kerb) stays its own
    quad. Quads are grown by 1 mm so that T-junctions between rows leave no cracks. Texture is procedural in
    world coordinates, so merging changes no pixel.
    """
    g = world.ground
    ny, nx = g.zone.shape
    vh = g.vertex_height
    flat = (vh[:-1, :-1] == vh[:-1, 1:]) & (vh[:-1, :-1] == vh[1:, :-1]) & (vh[:-1, :-1] == vh[1:, 1:])
    key = (g.zone.astype(np.int64) * 2 + g.paint) * 1_000_000 + g.instance
    key = np.where(flat, key, -2 - np.arange(ny * nx, dtype=np.int64).reshape(ny, nx))  # sloped: never merged
    key = np.where(g.keep, key, -1)
    start = np.ones((ny, nx), bool)
    start[:, 1:] = key[:, 1:] != key[:, :-1]
    first = np.flatnonzero(start)
    iy, ix0 = np.divmod(first, nx)
    ix1 = np.minimum(np.append(first[1:], ny * nx), (iy + 1) * nx) - iy * nx  # exclusive run end
    ok = g.keep[iy, ix0]
    iy, ix0, ix1 = iy[ok], ix0[ok], ix1[ok]
    eps = 1e-3
    xa, xb = g.x0 + ix0 * g.res - eps, g.x0 + ix1 * g.res + eps
    ya, yb = g.y0 + iy * g.res - eps, g.y0 + (iy + 1) * g.res + eps
    v00 = np.stack([xa, ya, vh[iy, ix0]], -1)
    v01 = np.stack([xb, ya, vh[iy, ix1]], -1)
    v10 = np.stack([xa, yb, vh[iy + 1, ix0]], -1)
    v11 = np.stack([xb, yb, vh[iy + 1, ix1]], -1)
    # counter-clockwise seen from above (normals up): (00, 01, 11) and (00, 11, 10)
    tri = np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)]).astype(np.float32)
    zone_mat = np.zeros(8, np.int32)
    for z, m in world.ground_materials.items():
        zone_mat[z] = m
    mat = np.where(g.paint[iy, ix0], world.paint_material, zone_mat[g.zone[iy, ix0]]).astype(np.int32)
    inst = (g.instance[iy, ix0] + id_offset).astype(np.uint16)
    return TriangleSoup(tri, np.concatenate([inst, inst]), np.concatenate([mat, mat]))


def static_soup(world: World, id_offset: int) -> TriangleSoup:
    """Ground + every object that does not move (posed at t = 0)."""
    parts = [ground_triangles(world, id_offset)]
    for inst in world.objects():
        if not inst.moving:
            parts.append(instance_triangles(inst, inst.T_world_obj(0.0), id_offset + inst.local_id))
    return TriangleSoup.concat(parts)


def dynamic_soup(world: World, t: float, id_offset: int) -> TriangleSoup:
    """Every moving object at scene time ``t`` (seconds)."""
    return TriangleSoup.concat([instance_triangles(inst, inst.T_world_obj(t), id_offset + inst.local_id)
                                for inst in world.objects() if inst.moving])
