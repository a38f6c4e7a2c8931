"""The density threshold sweep: geometric IoU and mIoU as functions of tau."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ._io import plt, save_figure


def save_tau_sweep(
    taus: Sequence[float],
    geometric_iou: Sequence[float],
    miou: Sequence[float],
    path: Path,
    chosen_tau: Optional[float] = None,
    title: str = "",
) -> Path:
    """PNG of IoU and mIoU (in %) over tau, with the evaluated tau marked."""
    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.asarray(taus, dtype=float)
    ax.plot(t, 100 * np.asarray(geometric_iou, dtype=float), "o-", label="geometric IoU")
    ax.plot(t, 100 * np.asarray(miou, dtype=float), "s-", label="mIoU")
    if chosen_tau is not None:
        ax.axvline(chosen_tau, color="grey", linestyle="--", label=f"tau = {chosen_tau:g}")
    ax.set_xlabel("density threshold tau")
    ax.set_ylabel("%")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title or "free-space threshold sweep (mask_camera)")
    return save_figure(fig, path)
