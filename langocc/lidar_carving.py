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

from typing import Optional, Sequence

import numpy as np

UNKNOWN, FREE, OCCUPIED = -1, 0, 1


def voxel_index(points: np.ndarray, bounds: Sequence[float], shape: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Integer voxel indices (N, 3) of ``points`` (N, 3) = ``floor((p - lo) / voxel_size)`` and whether each point
    lies inside the grid (N,)."""
    lo, hi = np.asarray(bounds[:3], np.float64), np.asarray(bounds[3:], np.float64)
    n = np.asarray(shape, np.int64)
    idx = np.floor((np.asarray(points, np.float64) - lo) / ((hi - lo) / n)).astype(np.int64)
    return idx, ((idx >= 0) & (idx < n)).all(axis=-1)


_CHUNK = 4096  # rays marched at a time: memory is _CHUNK x samples x 3


def _march(o: np.ndarray, u: np.ndarray, s: np.ndarray, bounds: Sequence[float], shape: Sequence[int]):
    """For chunks of rays ``o_r + s_k u_r`` (samples ``s`` (S,)): yields ``(start, flat, inside)``: the flat voxel
    index (C, S) of each sample (0 where outside) and whether it lies in the grid (C, S)."""
    n = np.asarray(shape, np.int64)
    lo = np.asarray(bounds[:3], np.float32)
    inv_size = n.astype(np.float32) / (np.asarray(bounds[3:], np.float32) - lo)
    for c in range(0, len(o), _CHUNK):
        g = ((o[c:c + _CHUNK, None, :] - lo) * inv_size).astype(np.float32) \
            + s[None, :, None] * (u[c:c + _CHUNK, None, :] * inv_size).astype(np.float32)
        idx = np.floor(g).astype(np.int64)
        inside = ((idx >= 0) & (idx < n)).all(axis=-1)
        yield c, np.where(inside, (idx[..., 0] * n[1] + idx[..., 1]) * n[2] + idx[..., 2], 0), inside


def carve_occupancy(origins: np.ndarray, points: np.ndarray, bounds: Sequence[float], shape: Sequence[int], *,
                    step: float, margin: float = 0.0, carve_rays: Optional[int] = None,
                    rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Label volume int8 (X, Y, Z) of ``UNKNOWN`` / ``FREE`` / ``OCCUPIED`` (module docstring) from returns
    ``points`` (N, 3) seen from ``origins`` (N, 3) or (3,).

    ``carve_rays``: carve free space along at most this many beams drawn at random (``rng``) from the N; every
    return still marks its voxel occupied. Memory and time are O(carve_rays x range / step).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, np.float64), points.shape)
    shape = tuple(int(s) for s in shape)
    labels = np.full(shape, UNKNOWN, np.int8)
    if len(points) == 0:
        return labels
    if step <= 0:
        raise ValueError(f"step must be > 0, got {step}")
    sel = np.arange(len(points))
    if carve_rays is not None and len(points) > carve_rays:
        sel = (rng or np.random.default_rng()).choice(len(points), size=carve_rays, replace=False)
    o, p = origins[sel], points[sel]
    seg = p - o
    length = np.linalg.norm(seg, axis=1)
    keep = length - margin > 0
    o, u, reach = o[keep], seg[keep] / np.maximum(length[keep], 1e-12)[:, None], length[keep] - margin
    if len(o):
        flat_labels = labels.reshape(-1)
        s = np.arange(0.0, float(reach.max()) + step, step, dtype=np.float32)
        for c, f, inside in _march(o, u, s, bounds, shape):
            ok = inside & (s[None, :] <= reach[c:c + _CHUNK, None])
            flat_labels[f[ok]] = FREE
    idx, inside = voxel_index(points, bounds, shape)
    idx = idx[inside]
    labels[idx[:, 0], idx[:, 1], idx[:, 2]] = OCCUPIED
    return labels


def carve_free_until_occupied(labels: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                              bounds: Sequence[float], *, step: float, max_range: float) -> np.ndarray:
    """Camera visibility on a carved volume: mark ``FREE`` every voxel that a ray ``o_r + s u_r``,
    ``0 <= s <= max_range`` (sampled every ``step``), crosses before its first ``OCCUPIED`` voxel; a ray that meets
    none empties its whole path inside the grid (it saw the sky or beyond the grid). Occupied voxels stay occupied.

    This is how Occ3D derives its camera mask from the LiDAR occupancy; applied to camera pixels without a LiDAR
    return it labels the air in front of the sky, which no LiDAR beam crosses. Returns ``labels`` (modified in
    place; int8 (X, Y, Z) as from :func:`carve_occupancy`).
    """
    if step <= 0 or max_range <= 0:
        raise ValueError(f"step and max_range must be > 0, got {step}, {max_range}")
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    u = np.asarray(directions, np.float64).reshape(-1, 3)
    if len(o) == 0:
        return labels
    flat = labels.reshape(-1)
    s = np.arange(0.0, max_range + 0.5 * step, step, dtype=np.float32)
    for _, f, inside in _march(o, u, s, bounds, labels.shape):
        hit = inside & (flat[f] == OCCUPIED)
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), len(s))  # samples before the first occupied one
        before = inside & (np.arange(len(s))[None, :] < first[:, None])
        flat[f[before]] = FREE
    return labels
