"""Multi-view consensus of a 2D teacher at surface points: the mean teacher feature of one 3D place over the views
of a window of keyframes.

The paper credits LangOcc's win over the projection of a noisy teacher to rendering: a voxel rendered into the
cameras of keyframes t-H..t+H is fitted to the mean of what those views show there, and the mean of many noisy
views is less wrong than one. These functions compute that mean directly at LiDAR surface points: every view's teacher feature at the pixels a
LiDAR return projects to, pooled per voxel of a static world frame over the window, read back at the current
keyframe's returns and pooled per teacher cell. ``benchmarks/consensus_targets.py`` applies them to cached keyframes.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch


def voxel_ids(points: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """Dense ids ``0..V-1`` of the voxels ``floor(p / voxel)`` holding each point (N, 3), and V (points in one voxel
    share an id; ids follow the voxels' lexicographic order)."""
    if voxel <= 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    if not len(pts):
        return np.zeros(0, dtype=np.int64), 0
    keys = np.floor(pts / voxel).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64), int(len(uniq))


def window_consensus(ids: Sequence[np.ndarray], feats: Sequence[np.ndarray], n_voxels: int,
                     horizon: int) -> list[np.ndarray]:
    """For every frame t of a sequence, the consensus at its own points:
    ``g_i = normalize( sum_{k = t-H .. t+H} sum_{j in frame k, id_j = id_i} f_j )`` (the window clamped to the
    sequence), ``ids[k]`` (M_k,) voxel ids from :func:`voxel_ids`, ``feats[k]`` (M_k, L) features of frame k's points.
    Returns (M_t, L) float32 per frame, unit rows. One pass: the window's per-voxel sums slide along the sequence
    (each frame added once and removed once, in float64: ``8 V L`` bytes)."""
    if len(ids) != len(feats):
        raise ValueError(f"ids and feats must have one entry per frame, got {len(ids)} and {len(feats)}")
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    T = len(ids)
    if T == 0:
        return []
    L = next((np.asarray(f).shape[1] for f in feats if np.asarray(f).ndim == 2), 0)
    acc = torch.zeros(max(n_voxels, 1), L, dtype=torch.float64)
    tensors = [(torch.from_numpy(np.asarray(i, dtype=np.int64)), torch.from_numpy(np.asarray(f, dtype=np.float64)))
               for i, f in zip(ids, feats)]
    for i, f in tensors:
        if len(i) and (int(i.min()) < 0 or int(i.max()) >= n_voxels):
            raise ValueError(f"voxel ids must lie in [0, {n_voxels}), got [{int(i.min())}, {int(i.max())}]")
        if f.shape != (len(i), L):
            raise ValueError(f"feats must be (M, {L}) beside M ids, got {tuple(f.shape)} for {len(i)} ids")
    lo, hi = 0, -1  # frames [lo, hi] are in acc
    out = []
    for t in range(T):
        new_lo, new_hi = max(t - horizon, 0), min(t + horizon, T - 1)
        while hi < new_hi:
            hi += 1
            acc.index_add_(0, *tensors[hi])
        while lo < new_lo:
            i, f = tensors[lo]
            acc.index_add_(0, i, f, alpha=-1.0)
            lo += 1
        g = acc[tensors[t][0]]
        out.append(torch.nn.functional.normalize(g, dim=1).float().numpy())
    return out


def cell_index(uv: np.ndarray, image_size: tuple[int, int], map_size: tuple[int, int]) -> np.ndarray:
    """Flat index ``row * w + col`` of the map cell holding each pixel (M, 2) (u right, v down) of an (H, W) image
    covered by an (h, w) map: ``col = floor(u w / W)``, ``row = floor(v h / H)``, clamped to the map."""
    H, W = image_size
    h, w = map_size
    uv = np.asarray(uv, dtype=np.float64)
    col = np.clip(np.floor(uv[:, 0] * w / W).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(uv[:, 1] * h / H).astype(np.int64), 0, h - 1)
    return row * w + col


def cell_means(values: np.ndarray, cells: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """``normalize( sum_{i: cell_i = c} v_i )`` per cell c (n_cells, L) float32 (zero rows where no value fell) and the
    number of values per cell (n_cells,)."""
    v = torch.from_numpy(np.asarray(values, dtype=np.float32))
    c = torch.from_numpy(np.asarray(cells, dtype=np.int64))
    sums = torch.zeros(n_cells, v.shape[1]).index_add_(0, c, v)
    counts = torch.bincount(c, minlength=n_cells)
    return torch.nn.functional.normalize(sums, dim=1).numpy(), counts.numpy()
