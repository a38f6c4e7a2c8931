"""The Occ3D-nuScenes colour map (the palette the Occ3D / SurroundOcc visualisations use), RGB uint8 per class.

Index = Occ3D class (0..16 semantic, 17 free), names in :data:`langocc.metrics.occupancy.OCC3D_CLASS_NAMES`.
"""
from __future__ import annotations

import numpy as np

from langocc.metrics.occupancy import OCC3D_CLASS_NAMES

OCC3D_COLORS: np.ndarray = np.array(
    [
        [0, 0, 0],  # 0 others
        [255, 120, 50],  # 1 barrier (orange)
        [255, 192, 203],  # 2 bicycle (pink)
        [255, 255, 0],  # 3 bus (yellow)
        [0, 150, 245],  # 4 car (blue)
        [0, 255, 255],  # 5 construction_vehicle (cyan)
        [200, 180, 0],  # 6 motorcycle (dark yellow)
        [255, 0, 0],  # 7 pedestrian (red)
        [255, 240, 150],  # 8 traffic_cone (light yellow)
        [135, 60, 0],  # 9 trailer (brown)
        [160, 32, 240],  # 10 truck (purple)
        [255, 0, 255],  # 11 driveable_surface (magenta)
        [139, 137, 137],  # 12 other_flat (grey)
        [75, 0, 75],  # 13 sidewalk (dark purple)
        [150, 240, 80],  # 14 terrain (light green)
        [230, 230, 250],  # 15 manmade (lavender)
        [0, 175, 0],  # 16 vegetation (green)
        [255, 255, 255],  # 17 free (white)
    ],
    dtype=np.uint8,
)
assert OCC3D_COLORS.shape == (len(OCC3D_CLASS_NAMES), 3)


def colorize(labels: np.ndarray, free_color: tuple[int, int, int] | None = None) -> np.ndarray:
    """RGB image ``(..., 3)`` uint8 of an Occ3D label array ``(...)`` (values 0..17; others clipped to 0).

    ``free_color`` overrides the colour of class 17 (e.g. a dark background for BEV pictures).
    """
    labels = np.asarray(labels).astype(np.int64)
    palette = OCC3D_COLORS.copy()
    if free_color is not None:
        palette[17] = free_color
    return palette[np.clip(labels, 0, len(palette) - 1)]
