"""Occupancy of a voxel grid from LiDAR returns by space carving (no labels: only where the beams stopped).

For returns ``p_k`` seen from ray origins ``o_k`` (camera centres or the LiDAR, in the grid frame) and a grid of
voxels ``v`` (bounds ``[x0, y0, z0, x1, y1, z1]``, shape ``(X, Y, Z)``):

* ``occupied(v)``  iff some return ``p_k`` lies in ``v``;
* ``free(v)``      iff ``v`` is not occupied and some segment ``o_k + s (p_k - o_k) / |p_k - o_k|``,
  ``0 <= s <= |p_k - o_k| - margin``, sampled every ``step`` metres, passes through ``v`` (the beam crossed it);
* otherwise unknown (behind surfaces, outside every beam).

Occupied wins over free, as in the LiDAR accumulation of Occ3D / OpenOccupancy: a grazing beam that crosses a
ground voxel before it hits the ground further on does not empty a voxel that other returns hit. With the returns
of a temporal window (2H+1 keyframes brought into one ego frame) this is the label-free part of how Occ3D's GT is
built (no semantics, no box-wise handling of moving objects).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from langocc.config import GridConfig
from langocc.model.lifting import frustum_voxel_index

UNKNOWN, FREE, OCCUPIED = -1, 0, 1
_CHUNK = 4096  # rays marched at a time: memory is _CHUNK x samples x 3


def _march(o: torch.Tensor, u: torch.Tensor, s: torch.Tensor, grid: GridConfig):
    """For chunks of rays ``o_r + s_k u_r`` (samples ``s`` (S,)): yields ``(start, flat, inside)``: the flat voxel
    index (C, S) of each sample (:func:`langocc.model.lifting.frustum_voxel_index`) and whether it is in the grid."""
    for c in range(0, len(o), _CHUNK):
        yield (c, *frustum_voxel_index(o[c:c + _CHUNK, None, :] + s[None, :, None] * u[c:c + _CHUNK, None, :], grid))


def carve_occupancy(origins: np.ndarray, points: np.ndarray, grid: GridConfig, *, step: float, margin: float = 0.0,
                    carve_rays: Optional[int] = None, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Label volume int8 (X, Y, Z) of ``UNKNOWN`` / ``FREE`` / ``OCCUPIED`` (module docstring) of ``grid`` from
    returns ``points`` (N, 3) seen from ``origins`` (N, 3) or (3,).

    ``carve_rays``: carve free space along at most this many beams drawn at random (``rng``) from the N; every
    return still marks its voxel occupied. Memory and time are O(carve_rays x range / step).
    """
    points = np.asarray(points, np.float32).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, np.float32), points.shape)
    labels = torch.full(tuple(grid.shape), UNKNOWN, dtype=torch.int8)
    if len(points) == 0:
        return labels.numpy()
    if step <= 0:
        raise ValueError(f"step must be > 0, got {step}")
    sel = np.arange(len(points))
    if carve_rays is not None and len(points) > carve_rays:
        sel = (rng or np.random.default_rng()).choice(len(points), size=carve_rays, replace=False)
    o, p = torch.from_numpy(np.ascontiguousarray(origins[sel])), torch.from_numpy(points[sel])
    length = torch.linalg.norm(p - o, dim=1)
    keep = length - margin > 0
    o, u, reach = o[keep], (p - o)[keep] / length[keep, None].clamp_min(1e-12), length[keep] - margin
    flat = labels.view(-1)
    if len(o):
        s = torch.arange(0.0, float(reach.max()) + step, step)
        for c, f, inside in _march(o, u, s, grid):
            flat[f[inside & (s[None, :] <= reach[c:c + _CHUNK, None])]] = FREE
    f, inside = frustum_voxel_index(torch.from_numpy(points), grid)
    flat[f[inside]] = OCCUPIED
    return labels.numpy()


def carve_free_until_occupied(labels: np.ndarray, origins: np.ndarray, directions: np.ndarray, grid: GridConfig, *,
                              step: float, max_range: float) -> np.ndarray:
    """Camera visibility on a carved volume: mark ``FREE`` every voxel that a ray ``o_r + s u_r``,
    ``0 <= s <= max_range`` (sampled every ``step``), crosses before its first ``OCCUPIED`` voxel; a ray that meets
    none empties its whole path inside the grid (it saw the sky or beyond the grid). Occupied voxels stay occupied.

    This is how Occ3D derives its camera mask from the LiDAR occupancy; applied to camera pixels without a LiDAR
    return it labels the air in front of the sky, which no LiDAR beam crosses. Returns ``labels`` (modified in
    place; int8 (X, Y, Z) of ``grid`` as from :func:`carve_occupancy`).
    """
    if step <= 0 or max_range <= 0:
        raise ValueError(f"step and max_range must be > 0, got {step}, {max_range}")
    o = torch.from_numpy(np.asarray(origins, np.float32).reshape(-1, 3))
    u = torch.from_numpy(np.asarray(directions, np.float32).reshape(-1, 3))
    flat = torch.from_numpy(labels).view(-1)  # shares memory with labels
    s = torch.arange(0.0, max_range + 0.5 * step, step)
    for _, f, inside in _march(o, u, s, grid):
        hit = inside & (flat[f] == OCCUPIED)
        first = torch.where(hit.any(dim=1), hit.to(torch.uint8).argmax(dim=1), len(s))  # first occupied sample
        flat[f[inside & (torch.arange(len(s))[None, :] < first[:, None])]] = FREE
    return labels
