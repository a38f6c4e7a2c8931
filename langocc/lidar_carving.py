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

from langocc.carving_march import march_free, mark_voxels
from langocc.config import GridConfig
from langocc.model.lifting import frustum_voxel_index

UNKNOWN, FREE, OCCUPIED = -1, 0, 1
BLOCK = 16  # samples per ray visited at a time by the march


def ray_box_interval(o: torch.Tensor, u: torch.Tensor, bounds, s_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays ``o_r + s u_r`` (o, u [R, 3]) cross the box ``bounds`` = (x0, y0, z0, x1, y1, z1), by slabs:
    ``s_in = max(0, max_a min(t0_a, t1_a))``, ``s_out = min(s_max, min_a max(t0_a, t1_a))`` with
    ``t{0,1}_a = (b{0,1}_a - o_a) / u_a``; an axis with ``u_a = 0`` bounds nothing when ``b0_a <= o_a <= b1_a`` and
    empties the interval otherwise. A ray that misses gets ``s_in > s_out``."""
    b = torch.tensor(bounds, dtype=o.dtype)
    lo, hi = b[:3], b[3:]
    zero = u == 0
    inv = 1.0 / torch.where(zero, torch.ones_like(u), u)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    inside_slab = (o >= lo) & (o <= hi)
    near = torch.where(zero, torch.where(inside_slab, -torch.inf, torch.inf), torch.minimum(t0, t1))
    far = torch.where(zero, torch.where(inside_slab, torch.inf, -torch.inf), torch.maximum(t0, t1))
    return near.amax(dim=1).clamp_min(0.0), far.amin(dim=1).clamp_max(s_max)


def _grid_arrays(grid: GridConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``lo``, ``vs`` (float32, the tensors' values) and ``shape`` (int64) of the grid, for the compiled kernels."""
    return (np.asarray(grid.bounds[:3], np.float32), np.asarray(grid.voxel_size, np.float32),
            np.asarray(grid.shape, np.int64))


def carve_free(flat: torch.Tensor, o: torch.Tensor, u: torch.Tensor, step: float, s_max: float,
                s_limit: Optional[torch.Tensor], grid: GridConfig, *, stop_at_occupied: bool, block: int = BLOCK,
                compiled: bool = True) -> None:
    """Mark ``FREE`` in ``flat`` (the grid's labels, flat view) the voxel of every sample ``o_r + s_k u_r``,
    ``s_k = k step`` up to ``s_max`` (``torch.arange(0, s_max, step)``), inside the grid with ``s_k <= s_limit_r``
    (every sample when ``s_limit`` is None); with ``stop_at_occupied`` only the samples before the ray's first sample in
    an ``OCCUPIED`` voxel.

    The samples are visited ``block`` at a time from where each ray enters the grid (:func:`ray_box_interval`, two
    samples of margin each side), and a ray is dropped once it is past ``s_limit``, out of the grid or (with
    ``stop_at_occupied``) at an occupied voxel: the cost follows each ray's free path inside the grid, not the
    longest range, and the labels are those of visiting every sample.

    ``compiled`` (default): the same march ray by ray in compiled code (:func:`langocc.carving_march.march_free`,
    identical labels, no temporaries; ``benchmarks/bench_carving.py`` times both); False: the tensor march, ``block``
    samples of every active ray at a time."""
    s = torch.arange(0.0, s_max, step)
    n = len(s)
    if s_limit is None:
        s_limit = torch.full((len(o),), float(s[-1]))
    s_in, s_out = ray_box_interval(o, u, grid.bounds, float(s[-1]))
    s_out = torch.minimum(s_out, s_limit)
    k_next = (torch.floor(s_in / step).long() - 2).clamp_min(0)
    k_last = (torch.ceil(s_out / step).long() + 2).clamp_max(n - 1)
    if compiled:
        k_first = torch.where(s_in <= s_out, k_next, k_last + 1)  # k_first > k_last: the ray misses the grid
        march_free(flat.numpy(), o.to(torch.float32).contiguous().numpy(), u.to(torch.float32).contiguous().numpy(),
                   s.numpy(), k_first.numpy(), k_last.numpy(), s_limit.to(torch.float32).contiguous().numpy(),
                   *_grid_arrays(grid), stop_at_occupied, FREE, OCCUPIED)
        return
    active = torch.nonzero(s_in <= s_out).squeeze(1)
    j = torch.arange(block)
    while len(active):
        k = k_next[active, None] + j[None, :]  # (A, block) sample indices
        sk = s[k.clamp_max(n - 1)]
        p = o[active, None, :] + sk[..., None] * u[active, None, :]
        f, inside = frustum_voxel_index(p, grid)
        inside &= (k <= k_last[active, None]) & (sk <= s_limit[active, None])
        first = torch.full((len(active),), block)
        if stop_at_occupied:
            hit = inside & (flat[f] == OCCUPIED)
            first = torch.where(hit.any(dim=1), hit.to(torch.uint8).argmax(dim=1), first)
        flat[f[inside & (j[None, :] < first[:, None])]] = FREE
        k_next[active] += block
        active = active[(first == block) & (k_next[active] <= k_last[active])]


def carve_occupancy(origins: np.ndarray, points: np.ndarray, grid: GridConfig, *, step: float, margin: float = 0.0,
                    carve_rays: Optional[int] = None, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """Label volume int8 (X, Y, Z) of ``UNKNOWN`` / ``FREE`` / ``OCCUPIED`` (module docstring) of ``grid`` from
    returns ``points`` (N, 3) seen from ``origins`` (N, 3) or (3,).

    ``carve_rays``: carve free space along at most this many beams drawn at random (``rng``) from the N; every
    return still marks its voxel occupied. Time is O(carve_rays x free path in the grid / step) (:func:`carve_free`).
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
        carve_free(flat, o, u, step, float(reach.max()) + step, reach, grid, stop_at_occupied=False)
    mark_voxels(flat.numpy(), np.ascontiguousarray(points), *_grid_arrays(grid), OCCUPIED)
    return labels.numpy()


def carve_free_until_occupied(labels: np.ndarray, origins: np.ndarray, directions: np.ndarray, grid: GridConfig, *,
                              step: float, max_range: float, block: int = BLOCK) -> np.ndarray:
    """Camera visibility on a carved volume: mark ``FREE`` every voxel that a ray ``o_r + s u_r``,
    ``0 <= s <= max_range`` (sampled at ``s_k = k step``), crosses before its first ``OCCUPIED`` voxel; a ray that
    meets none empties its whole path inside the grid (it saw the sky or beyond the grid). Occupied voxels stay
    occupied.

    This is how Occ3D derives its camera mask from the LiDAR occupancy; applied to camera pixels without a LiDAR
    return it labels the air in front of the sky, which no LiDAR beam crosses. Returns ``labels`` (modified in
    place; int8 (X, Y, Z) of ``grid`` as from :func:`carve_occupancy`).

    The march (:func:`carve_free`) visits each ray's samples from where it enters the grid to its first occupied
    voxel only; the labels are those of visiting every ``s_k``.
    """
    if step <= 0 or max_range <= 0:
        raise ValueError(f"step and max_range must be > 0, got {step}, {max_range}")
    o = torch.from_numpy(np.asarray(origins, np.float32).reshape(-1, 3))
    u = torch.from_numpy(np.asarray(directions, np.float32).reshape(-1, 3))
    carve_free(torch.from_numpy(labels).view(-1), o, u, step, max_range + 0.5 * step, None, grid,  # shares memory
                stop_at_occupied=True, block=block)
    return labels
