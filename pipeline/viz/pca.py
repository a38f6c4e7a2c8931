"""Rendered-feature PCA vs teacher PCA per camera (the paper's appendix figure of rendered feature maps).

Each column (teacher, rendered) gets its own 3-component PCA, fitted on the pixels of all cameras of that
column together, so colours are comparable across cameras but not across columns (as in the paper).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from sklearn.decomposition import PCA

from ._io import camera_grid, save_figure


def pca_rgb(feature_maps: Sequence[np.ndarray], max_fit: int = 20000, seed: int = 0) -> list[np.ndarray]:
    """Project (h, w, L) maps on their first 3 principal components; (h, w, 3) float in [0, 1] each.

    ``rgb = clip((x - mean) V_3 - q_1) / (q_99 - q_1)`` per component, with q the 1 / 99 percentiles over all
    pixels; the PCA is fitted on at most ``max_fit`` pixels drawn from all maps together.
    """
    flat = [np.asarray(m, dtype=np.float32).reshape(-1, m.shape[-1]) for m in feature_maps]
    allx = np.concatenate(flat)
    rng = np.random.default_rng(seed)
    fit = allx[rng.choice(len(allx), size=min(max_fit, len(allx)), replace=False)]
    pca = PCA(n_components=min(3, fit.shape[1], len(fit)), random_state=seed).fit(fit)
    proj = pca.transform(allx)
    if proj.shape[1] < 3:
        proj = np.pad(proj, ((0, 0), (0, 3 - proj.shape[1])))
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    proj = np.clip((proj - lo) / np.maximum(hi - lo, 1e-8), 0, 1)
    out, start = [], 0
    for m, f in zip(feature_maps, flat):
        out.append(proj[start : start + len(f)].reshape(*m.shape[:2], 3))
        start += len(f)
    return out


def save_feature_pca(
    images: Sequence[np.ndarray],
    teacher: Sequence[np.ndarray],
    rendered: Sequence[np.ndarray],
    camera_names: Sequence[str],
    path: Path,
    title: str = "",
) -> Path:
    """PNG grid: one row per camera with the image, the teacher feature PCA and the rendered feature PCA.

    Args:
        images: (H, W, 3) uint8 per camera.
        teacher: (h, w, L) teacher feature map per camera.
        rendered: (h, w, L) feature map volume-rendered from the model's voxels per camera (same size as teacher).
    """
    t_rgb, r_rgb = pca_rgb(teacher), pca_rgb(rendered)
    fig, _ = camera_grid((("image", images), ("teacher (PCA)", t_rgb), ("rendered (PCA)", r_rgb)), camera_names,
                         width=10, row_height=2.0)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
