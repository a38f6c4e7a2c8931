"""LiDAR depth targets for the LSS depth distribution (BEVDepth's depth supervision; no labels).

The paper starts from a BEVDet4D-Stereo checkpoint whose depth net was trained against LiDAR depth. These are the
targets of that loss, for one camera at the model input size:

* a LiDAR return ``p`` (ego(t0)) is in camera ``c`` at ``q = inv(T_ego_cam) p``, depth ``z = q_z`` and pixel
  ``(u, v) = (K q)_{xy} / z``; it counts when ``z > 0`` and the pixel is inside the image;
* it falls in the feature cell ``(floor((v + 1/2) h / H), floor((u + 1/2) w / W))`` of the ``(h, w)`` depth map
  (pixel centres at integers, as :func:`langocc.model.lifting.frustum_points`);
* a cell's depth is the smallest ``z`` among its returns (the visible surface, BEVDepth's
  ``get_downsampled_gt_depth``), and its target bin is the nearest bin centre
  ``k = round((z - d_min) / step)``, kept when ``0 <= k < D``; cells without a return are ``-1`` (no loss).

:func:`langocc.losses.depth_distribution_bce` is the loss on these targets.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from langocc.geometry import invert_transform, project_points, transform_points
from langocc.model.lifting import depth_bin_centres

__all__ = ["NO_DEPTH", "depth_bin_targets"]

NO_DEPTH = -1
"""Target of a feature cell without a LiDAR return."""


def depth_bin_targets(points: Sequence[np.ndarray], K: np.ndarray, T_ego_cam: np.ndarray,
                      image_hw: tuple[int, int], feat_hw: tuple[int, int],
                      depth_bins: tuple[float, float, float]) -> np.ndarray:
    """``(N, h, w)`` int16 depth-bin targets of N cameras (module docstring).

    Args:
        points: N arrays (M_n, 3) of LiDAR returns in ego(t0), those to project into camera n (any camera's
            returns may be given: those it does not see are dropped).
        K: (N, 3, 3) intrinsics at ``image_hw``.
        T_ego_cam: (N, 4, 4) camera -> ego(t0).
        image_hw: (H, W) of the model input.
        feat_hw: (h, w) of the depth distribution.
        depth_bins: ``model.depth_bins`` (d_min, d_max, step): centres ``d_min + k step``, k < D.
    """
    (H, W), (h, w) = image_hw, feat_hw
    d_min, _, step = depth_bins
    n_bins = int(depth_bin_centres(depth_bins).numel())
    out = np.full((len(points), h, w), NO_DEPTH, dtype=np.int16)
    for n, p in enumerate(points):
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        if not len(p):
            continue
        uv, z = project_points(K[n], transform_points(invert_transform(np.asarray(T_ego_cam[n], np.float64)), p))
        front = z > 1e-6
        (u, v), z = uv[front].T, z[front]
        inside = (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
        u, v, z = u[inside], v[inside], z[inside]
        row = np.minimum(np.floor((v + 0.5) * h / H).astype(np.int64), h - 1)
        col = np.minimum(np.floor((u + 0.5) * w / W).astype(np.int64), w - 1)
        nearest = np.full(h * w, np.inf)
        np.minimum.at(nearest, row * w + col, z)
        seen = np.isfinite(nearest)
        k = np.rint((nearest[seen] - d_min) / step).astype(np.int64)
        ok = (k >= 0) & (k < n_bins)
        flat = out[n].reshape(-1)
        flat[np.flatnonzero(seen)[ok]] = k[ok]
    return out
