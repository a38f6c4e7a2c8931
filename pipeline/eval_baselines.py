"""The trivial baselines every evaluation figure is reported beside.

* **ground-height geometry** (uses nothing at test time): every column of the Occ3D grid is occupied in the one
  voxel layer that holds the ego's ground plane ``z = 0`` (the ego frame's origin is on the ground), labelled
  driveable surface; every other voxel is free. A model that finds only the road scores about this.
* **teacher projected onto LiDAR** (uses camera + LiDAR at test time): the 2D teacher's features sampled at each
  LiDAR point's pixels (the paper's MaskCLIP row); scored in :mod:`langocc.pipeline.evaluate` for retrieval, and
  for occupancy through :func:`teacher_lidar_occupancy`: the keyframe's sweep voxelised, each voxel that holds a
  seen point labelled by its points' summed teacher feature, every other voxel free.
* **chance** (retrieval): a scorer that ranks points at random has expected AP equal to the query's positive rate,
  ``E[AP] = n_pos / n``; chance mAP is its mean over the queries.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from langocc.config import GridConfig
from langocc.metrics.occupancy import FREE_CLASS, OCC3D_CLASS_NAMES
from langocc.metrics.retrieval import QueryAP

GROUND_CLASS = OCC3D_CLASS_NAMES.index("driveable_surface")
"""The class the ground-height baseline predicts for its occupied voxels."""


def ground_height_prediction(grid: GridConfig, ground_z: float = 0.0) -> np.ndarray:
    """``(X, Y, Z)`` uint8 labels: ``GROUND_CLASS`` in the layer k with ``z_k <= ground_z < z_{k+1}``, free
    (``FREE_CLASS``) elsewhere; ``z_k = z_min + k dz``. Raises ValueError when ``ground_z`` is outside the grid."""
    z_min, z_max, nz = grid.bounds[2], grid.bounds[5], grid.shape[2]
    if not z_min <= ground_z < z_max:
        raise ValueError(f"ground height {ground_z} m is outside the grid's z range [{z_min}, {z_max})")
    layer = min(int(np.floor((ground_z - z_min) / grid.voxel_size[2])), nz - 1)
    pred = np.full(tuple(grid.shape), FREE_CLASS, dtype=np.uint8)
    pred[:, :, layer] = GROUND_CLASS
    return pred


def teacher_lidar_occupancy(points: np.ndarray, features: np.ndarray, seen: np.ndarray, grid: GridConfig,
                            text_embeddings: np.ndarray, prompt_label: np.ndarray) -> np.ndarray:
    """``(X, Y, Z)`` uint8 labels of the teacher projected onto one LiDAR sweep, voxelised.

    A voxel v is occupied iff it holds a point p that a camera sees; its label is
    ``occ3d(argmax_q <sum_{p in v} f_p, t_q>)``, the prompt q closest to the voxel's mean teacher feature (the sum
    and the mean have the same argmax); every other voxel is free (``FREE_CLASS``). Point p is in voxel
    ``floor((p - min) / voxel_size)`` when that index is inside the grid
    (:func:`langocc.model.lifting.frustum_voxel_index`, as the carving labels).

    Args:
        points: (N, 3) in the grid (ego) frame.
        features: (N, L) the teacher's features at the points' pixels
            (:func:`langocc.pipeline.eval_scoring.project_teacher_onto_points`), L2-normalised.
        seen: (N,) bool, the points some camera sees.
        grid: the label grid.
        text_embeddings: (P, L) the vocabulary's prompts in the features' space.
        prompt_label: (P,) Occ3D label 0..16 of each prompt.
    """
    import torch

    from langocc.model.lifting import frustum_voxel_index

    flat, inside = (t.numpy() for t in frustum_voxel_index(torch.from_numpy(np.asarray(points, np.float64)), grid))
    keep = np.asarray(seen, dtype=bool) & inside
    shape = tuple(grid.shape)
    voxels, inverse = np.unique(flat[keep], return_inverse=True)
    summed = np.zeros((voxels.size, features.shape[1]), dtype=np.float64)
    np.add.at(summed, inverse, np.asarray(features, dtype=np.float64)[keep])
    t = np.asarray(text_embeddings, dtype=np.float64)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    out = np.full(int(np.prod(shape)), FREE_CLASS, dtype=np.uint8)
    if voxels.size:
        out[voxels] = np.asarray(prompt_label)[(summed @ t.T).argmax(axis=1)]
    return out.reshape(shape)


def chance_ap(query: QueryAP, visible: bool = True, no_positive: str = "zero") -> float:
    """Expected AP of a random ranking of the query's scored points: ``n_pos / n``; without a positive 0
    (``no_positive="zero"``, the authors' AP rule, :func:`langocc.metrics.retrieval.average_precision`) or nan."""
    n_pos, n = ((query.n_positive_visible, query.n_visible) if visible
                else (query.n_positive_in_grid, query.n_in_grid))
    if n and n_pos:
        return float(n_pos) / n
    return 0.0 if no_positive == "zero" else float("nan")


def chance_aps(per_query: Sequence[QueryAP], visible: bool = True) -> list[float]:
    """:func:`chance_ap` of every query."""
    return [chance_ap(q, visible) for q in per_query]
