"""Bird's-eye view of semantic occupancy: predicted vs ground truth in the Occ3D colours.

BEV convention (ego frame, x forward, y left): image row 0 is the largest x (ahead), column 0 the largest y
(left), so the picture looks down on the car with the driving direction up: ``img = column_labels[::-1, ::-1]``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from langocc.metrics.occupancy import FREE_CLASS, OCC3D_CLASS_NAMES
from langocc.occ3d_colors import OCC3D_COLORS, colorize

from ._io import plt, save_figure

BEV_FREE_COLOR = (40, 40, 40)


def bev_labels(labels: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """(X, Y) label of the highest non-free voxel of each column of an (X, Y, Z) label volume (17 if none).

    Voxels outside ``mask`` (when given) count as free.
    """
    labels = np.asarray(labels)
    occ = labels != FREE_CLASS
    if mask is not None:
        occ &= np.asarray(mask).astype(bool)
    Z = labels.shape[2]
    top = Z - 1 - np.argmax(occ[:, :, ::-1], axis=2)  # index of the highest occupied voxel
    out = np.take_along_axis(labels, top[:, :, None], axis=2)[:, :, 0]
    return np.where(occ.any(axis=2), out, FREE_CLASS).astype(np.uint8)


def bev_image(labels: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """(X, Y, 3) uint8 RGB BEV picture of a label volume, driving direction up."""
    return colorize(bev_labels(labels, mask)[::-1, ::-1], free_color=BEV_FREE_COLOR)


def save_semantic_bev(
    pred: np.ndarray,
    gt: np.ndarray,
    path: Path,
    mask_camera: Optional[np.ndarray] = None,
    bounds: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
    title: str = "",
) -> Path:
    """PNG with predicted (left) and ground-truth (right) BEV semantics, both restricted to ``mask_camera``."""
    extent = (bounds[4], bounds[1], bounds[0], bounds[3])  # y from +max (left) to min, x from min (bottom) to max
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.6))
    for ax, vol, name in ((axes[0], pred, "prediction"), (axes[1], gt, "ground truth")):
        ax.imshow(bev_image(vol, mask_camera), extent=extent, interpolation="nearest")
        ax.set_title(name + (" (mask_camera)" if mask_camera is not None else ""))
        ax.set_xlabel("y [m] (left <-)")
        ax.set_ylabel("x [m] (forward)")
        ax.plot([0], [0], marker="^", color="white", markersize=7)
    present = sorted(set(np.unique(bev_labels(pred, mask_camera))) | set(np.unique(bev_labels(gt, mask_camera))))
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=OCC3D_COLORS[c] / 255.0) for c in present if c != FREE_CLASS
    ]
    names = [OCC3D_CLASS_NAMES[c] for c in present if c != FREE_CLASS]
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 6) or 1, fontsize=8)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(bottom=0.18)
    return save_figure(fig, path)
