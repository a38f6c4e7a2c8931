"""Text-query heatmaps: the similarity of every occupied voxel to a text, from above and through a camera."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from langocc.config import GridConfig
from langocc.geometry import project_points, transform_points

from ._io import plt, save_figure

CMAP = "turbo"


def bev_similarity(similarity: np.ndarray, density: np.ndarray, tau: float) -> np.ndarray:
    """(X, Y) maximum similarity over the occupied (density >= tau) voxels of each column; nan where none."""
    occ = np.asarray(density) >= tau
    s = np.where(occ, np.asarray(similarity, dtype=np.float32), -np.inf).max(axis=2)
    return np.where(np.isfinite(s), s, np.nan)


def _range(similarity: np.ndarray, occ: np.ndarray) -> tuple[float, float]:
    vals = similarity[occ]
    if vals.size == 0:
        return -1.0, 1.0
    lo, hi = np.percentile(vals, 2), np.percentile(vals, 99.5)
    return float(lo), float(max(hi, lo + 1e-6))


def save_query_bev(
    similarity: np.ndarray,
    density: np.ndarray,
    tau: float,
    path: Path,
    text: str,
    bounds: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
) -> Path:
    """PNG: BEV of the column-wise maximum cosine similarity to ``text`` (driving direction up, ego at the centre)."""
    bev = bev_similarity(similarity, density, tau)[::-1, ::-1]
    vmin, vmax = _range(np.asarray(similarity), np.asarray(density) >= tau)
    fig, ax = plt.subplots(figsize=(6.4, 6))
    ax.set_facecolor((0.15, 0.15, 0.15))
    im = ax.imshow(bev, extent=(bounds[4], bounds[1], bounds[0], bounds[3]), cmap=CMAP, vmin=vmin, vmax=vmax,
                   interpolation="nearest")
    ax.plot([0], [0], marker="^", color="white", markersize=8)
    ax.set_xlabel("y [m] (left <-)")
    ax.set_ylabel("x [m] (forward)")
    ax.set_title(f'"{text}": cosine similarity (occupied voxels, tau={tau:g})')
    fig.colorbar(im, ax=ax, fraction=0.046)
    return save_figure(fig, path)


def save_query_perspective(
    similarity: np.ndarray,
    density: np.ndarray,
    tau: float,
    grid: GridConfig,
    image: np.ndarray,
    K: np.ndarray,
    T_ego_cam: np.ndarray,
    path: Path,
    text: str,
    camera_name: str = "",
    max_depth: Optional[float] = None,
) -> Path:
    """PNG: occupied voxels seen through a camera (painter's order, far to near), coloured by similarity, over
    the camera image.

    Args:
        similarity, density: (X, Y, Z) volumes on ``grid`` (ego frame of the keyframe).
        image: (H, W, 3) uint8; K (3, 3) at that size; T_ego_cam (4, 4) camera -> ego of the keyframe.
    """
    occ = np.asarray(density) >= tau
    idx = np.argwhere(occ)
    lo = np.asarray(grid.bounds[:3])
    vs = np.asarray(grid.voxel_size)
    centres = lo + (idx + 0.5) * vs
    uv, z = project_points(K, transform_points(np.linalg.inv(np.asarray(T_ego_cam, dtype=np.float64)), centres))
    h, w = image.shape[:2]
    ok = (z > 0.5) & np.isfinite(uv).all(axis=1)
    ok &= (uv[:, 0] > -20) & (uv[:, 0] < w + 20) & (uv[:, 1] > -20) & (uv[:, 1] < h + 20)
    if max_depth is not None:
        ok &= z < max_depth
    sim = np.asarray(similarity)[occ][ok]
    uv, z = uv[ok], z[ok]
    order = np.argsort(-z)  # far first: near voxels are drawn over them
    vmin, vmax = _range(np.asarray(similarity), occ)
    fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.6))
    ax.imshow(image, alpha=0.55)
    # a voxel of edge s at depth z covers about s * fx / z pixels
    px = np.clip(float(vs.mean()) * float(K[0, 0]) / np.maximum(z[order], 1e-3), 1.0, 60.0)
    dpi_scale = fig.dpi * 8 / w  # points per image pixel (figure width 8 in spans w pixels)
    sc = ax.scatter(uv[order, 0], uv[order, 1], c=sim[order], s=(px * dpi_scale * 72 / fig.dpi) ** 2, marker="s",
                    cmap=CMAP, vmin=vmin, vmax=vmax, linewidths=0, alpha=0.85)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    ax.set_title(f'"{text}" {camera_name}'.strip())
    fig.colorbar(sc, ax=ax, fraction=0.03)
    return save_figure(fig, path)
