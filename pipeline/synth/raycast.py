"""Batched ray casting with Intel Embree (through the ``embreex`` bindings).

Why Embree: every camera pixel and LiDAR beam of the world is one ray (about 0.6 M rays per keyframe at image
scale 0.25); Embree's BVH traversal casts a NumPy batch of rays in one call at several million rays per second
per core, while brute-force ray/primitive tests in Python are orders of magnitude too slow and a rasteriser
would not give the LiDAR beams. ``embreex`` ships manylinux wheels (no compiler), and trimesh uses it too.

The static part of a scene (ground, buildings, parked objects) is one Embree scene built once; the moving
objects form a small second scene built per sensor timestamp; a ray's hit is the nearer of the two.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import mesh_construction, rtcore_scene

from .meshes import TriangleSoup


@dataclass
class Hits:
    """Per-ray results: distance (inf on a miss), instance id (0 on a miss), material id (-1), unit normal."""

    distance: np.ndarray  # (n_rays,) float32, along the unit ray direction
    instance: np.ndarray  # (n_rays,) uint16
    material: np.ndarray  # (n_rays,) int32
    normal: np.ndarray  # (n_rays, 3) float32, facing the ray origin

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.distance)


class MeshScene:
    """One Embree scene over a triangle soup."""

    def __init__(self, soup: TriangleSoup):
        self.soup = soup
        self.scene = None
        if len(soup.triangles):
            self.scene = rtcore_scene.EmbreeScene()
            mesh_construction.TriangleMesh(self.scene, np.ascontiguousarray(soup.triangles, dtype=np.float32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays (n_rays, 3) from ``origins`` along unit ``directions``."""
        n = len(directions)
        dist = np.full(n, np.inf, np.float32)
        inst = np.zeros(n, np.uint16)
        mat = np.full(n, -1, np.int32)
        normal = np.zeros((n, 3), np.float32)
        if self.scene is None or n == 0:
            return Hits(dist, inst, mat, normal)
        out = self.scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                             np.ascontiguousarray(directions, dtype=np.float32), output=1)
        prim = out["primID"]
        ok = prim >= 0
        dist[ok] = out["tfar"][ok]
        inst[ok] = self.soup.instance[prim[ok]]
        mat[ok] = self.soup.material[prim[ok]]
        ng = out["Ng"][ok].astype(np.float32)
        ng /= np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-12)
        flip = np.einsum("ij,ij->i", ng, directions[ok]) > 0
        ng[flip] *= -1
        normal[ok] = ng
        return Hits(dist, inst, mat, normal)


    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(n_rays,) bool: the ray from ``origins`` along ``directions`` hits something (Embree occlusion query)."""
        if self.scene is None or len(directions) == 0:
            return np.zeros(len(directions), bool)
        out = self.scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                             np.ascontiguousarray(directions, dtype=np.float32), query="OCCLUDED")
        return np.asarray(out) != -1


def cast_nearest(scenes: list[MeshScene], origins: np.ndarray, directions: np.ndarray) -> Hits:
    """Nearest hit over several scenes (static + dynamic)."""
    best = scenes[0].cast(origins, directions)
    for sc in scenes[1:]:
        if sc.scene is None:
            continue
        h = sc.cast(origins, directions)
        closer = h.distance < best.distance
        best.distance[closer] = h.distance[closer]
        best.instance[closer] = h.instance[closer]
        best.material[closer] = h.material[closer]
        best.normal[closer] = h.normal[closer]
    return best
