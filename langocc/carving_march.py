"""The carving march compiled (numba): ray by ray, sample by sample, with the arithmetic of the tensor march.

For ray r (origin ``o_r``, unit direction ``u_r``) and the sample distances ``s_k`` (``s``, float32), the samples
``k_first_r <= k <= k_last_r`` with ``s_k <= s_limit_r`` are visited in order; sample k lies in voxel

    ijk = floor((o_r + s_k u_r - lo) / vs)          (float32: multiply, add, subtract, divide, as the tensors do)

when ``0 <= ijk < shape``, flat index ``(i Y + j) Z + k``. Each such voxel becomes ``free``; with
``stop_at_occupied`` the ray stops at its first sample in an ``occupied`` voxel (that voxel stays as it is).

The labels are those of the tensor march (:func:`langocc.lidar_carving.carve_free` with ``compiled=False``) to the bit: the same
float32 operations in the same order, no fused multiply-add. A ray costs its own samples only (no block of
samples past its stop), and no temporaries are made.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["march_free", "mark_voxels"]


@numba.njit(cache=True, nogil=True)
def march_free(flat, o, u, s, k_first, k_last, s_limit, lo, vs, shape, stop_at_occupied, free, occupied):  # pragma: no cover - compiled
    """Mark ``free`` in ``flat`` (int8, the grid's labels, flat) along every ray (module docstring). ``o``, ``u``
    (R, 3) float32; ``s`` (n,) float32; ``k_first``, ``k_last`` (R,) int64 (a ray with ``k_first > k_last`` visits
    nothing); ``s_limit`` (R,) float32; ``lo``, ``vs`` (3,) float32; ``shape`` (3,) int64."""
    X, Y, Z = shape[0], shape[1], shape[2]
    for r in range(o.shape[0]):
        ox, oy, oz = o[r, 0], o[r, 1], o[r, 2]
        ux, uy, uz = u[r, 0], u[r, 1], u[r, 2]
        lim = s_limit[r]
        for k in range(k_first[r], k_last[r] + 1):
            sk = s[k]
            if sk > lim:
                break
            i = np.floor(((ox + sk * ux) - lo[0]) / vs[0])
            j = np.floor(((oy + sk * uy) - lo[1]) / vs[1])
            h = np.floor(((oz + sk * uz) - lo[2]) / vs[2])
            if i < 0 or j < 0 or h < 0 or i >= X or j >= Y or h >= Z:
                continue
            f = (int(i) * Y + int(j)) * Z + int(h)
            if stop_at_occupied and flat[f] == occupied:
                break
            flat[f] = free


@numba.njit(cache=True, nogil=True)
def mark_voxels(flat, points, lo, vs, shape, value):  # pragma: no cover - compiled
    """Set ``flat[v] = value`` for the voxel v of every point inside the grid: ``ijk = floor((p - lo) / vs)`` in
    float32, as :func:`langocc.model.lifting.frustum_voxel_index` computes it. ``points`` (N, 3) float32."""
    X, Y, Z = shape[0], shape[1], shape[2]
    for n in range(points.shape[0]):
        i = np.floor((points[n, 0] - lo[0]) / vs[0])
        j = np.floor((points[n, 1] - lo[1]) / vs[1])
        h = np.floor((points[n, 2] - lo[2]) / vs[2])
        if i < 0 or j < 0 or h < 0 or i >= X or j >= Y or h >= Z:
            continue
        flat[(int(i) * Y + int(j)) * Z + int(h)] = value
