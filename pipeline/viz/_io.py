"""Atomic PNG writing for matplotlib figures, and the per-camera grid of images that several pictures share."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    """Write ``fig`` as PNG to ``path`` via a temporary name + ``os.replace``; closes the figure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


def camera_grid(columns: Sequence[tuple[str, Sequence]], camera_names: Sequence[str], width: float, row_height: float):
    """A figure with one row per camera and one column per ``(title, images)`` of ``columns``, each image shown
    pixel for pixel without ticks, column titles on top and camera names on the left. Returns ``(fig, axes)``
    (axes [n_cameras, n_columns]) for drawing on top."""
    n = len(camera_names)
    fig, axes = plt.subplots(n, len(columns), figsize=(width, row_height * n + 0.6), squeeze=False)
    for j, (name, images) in enumerate(columns):
        for i in range(n):
            ax = axes[i, j]
            ax.imshow(images[i], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(name)
            if j == 0:
                ax.set_ylabel(camera_names[i], fontsize=8)
    return fig, axes
