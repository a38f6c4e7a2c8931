"""Picture of one augmented training sample: each camera's input before and after the augmentation, with LiDAR
points drawn where the sample's own geometry puts them (a check that images, intrinsics, poses and rays agree)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ._io import camera_grid, save_figure


def camera_pixels(points: np.ndarray, K: np.ndarray, T_ego_cam: np.ndarray, image_hw: Sequence[int]):
    """Pixels ``uv`` (P, 2), depths ``z`` (P,) and visibility (P,) bool of ego-frame ``points`` (P, 3) in a camera
    (``T_ego_cam`` camera -> ego; ``K`` 3x3, also an affine-augmented one): ``x = T_ego_cam^-1 p``,
    ``uv = (K x)_{0,1} / z``; visible = ``z > 0.1`` and inside the ``image_hw`` image (pixel-centre convention)."""
    T = np.linalg.inv(np.asarray(T_ego_cam, np.float64))
    x = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
    z = x[:, 2]
    q = x @ np.asarray(K, np.float64).T
    uv = q[:, :2] / np.where(np.abs(q[:, 2:]) > 1e-9, q[:, 2:], 1e-9)
    h, w = image_hw
    ok = (z > 0.1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    return uv, z, ok


def save_augmentation_preview(before: Sequence[np.ndarray], after: Sequence[np.ndarray],
                              points_before: Sequence[tuple[np.ndarray, np.ndarray]],
                              points_after: Sequence[tuple[np.ndarray, np.ndarray]],
                              camera_names: Sequence[str], path: Path, title: str = "") -> Path:
    """PNG grid, one row per camera: the input image with its LiDAR points ``(uv, depth)`` (left) and the augmented
    input with the points the augmented sample projects into it (right), coloured by depth (0-40 m)."""
    fig, axes = camera_grid((("input", before), ("augmented", after)), camera_names, width=9, row_height=1.9)
    for i, row in enumerate(axes):
        for ax, im, (uv, z) in zip(row, (before[i], after[i]), (points_before[i], points_after[i])):
            if len(uv):
                ax.scatter(uv[:, 0], uv[:, 1], c=np.clip(z, 0, 40), s=2.0, cmap="turbo", vmin=0, vmax=40,
                           linewidths=0)
            ax.set_xlim(-0.5, im.shape[1] - 0.5)
            ax.set_ylim(im.shape[0] - 0.5, -0.5)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi=90)
