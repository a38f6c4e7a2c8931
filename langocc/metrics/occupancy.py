"""Occ3D-nuScenes semantic occupancy metrics, computed exactly as the Occ3D benchmark code does.

Classes (``semantics`` values): 0..16 the 16 lidarseg evaluation classes plus 0 'others', 17 'free'.
Only voxels with ``mask_camera`` are scored. The confusion matrix is accumulated over the whole evaluation
set first; the metrics are computed once from the summed matrix (Occ3D's ``Metric_mIoU`` does the same).

* per-class IoU: ``IoU_c = M[c, c] / (sum_j M[c, j] + sum_i M[i, c] - M[c, c])``, rows = ground truth,
  columns = prediction; ``nan`` where the class is neither in the ground truth nor predicted (0 / 0).
* mIoU: ``nanmean(IoU_0 .. IoU_16)`` (the free class 17 is excluded, 'others' is included).
* geometric IoU: occupied = classes 0..16, free = 17;
  ``IoU_geo = TP / (TP + FP + FN)`` with ``TP = sum M[:17, :17]``, ``FN = sum M[:17, 17]``, ``FP = sum M[17, :17]``.
* occupied recall (a diagnostic, not an Occ3D metric): per class c, ``1 - M[c, 17] / sum_j M[c, j]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

OCC3D_CLASS_NAMES: tuple[str, ...] = (
    "others",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
)
"""Occ3D-nuScenes class names by index (0..16 semantic, 17 free)."""

N_CLASSES = 18
"""Classes in the confusion matrix (0..16 semantic + 17 free)."""
N_SEMANTIC_CLASSES = 17
"""Classes averaged by mIoU (0..16)."""
FREE_CLASS = 17


def confusion_matrix(
    pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None, n_classes: int = N_CLASSES
) -> np.ndarray:
    """Confusion matrix ``M[gt, pred]`` counting voxels, restricted to ``mask``.

    ``M = bincount(n * gt + pred, minlength=n^2).reshape(n, n)`` over voxels where ``mask`` is true and
    ``0 <= gt < n`` (Occ3D's ``fast_hist``).

    Args:
        pred: predicted class per voxel, any shape (e.g. ``(X, Y, Z)``), integer values in ``[0, n)``.
        gt: ground-truth class per voxel, same shape.
        mask: optional boolean/0-1 array of the same shape (``mask_camera``); voxels where it is 0 are ignored.
        n_classes: n (18 for Occ3D).

    Returns:
        ``(n, n)`` int64 matrix, rows = ground truth, columns = prediction.

    Example: ``confusion_matrix(np.array([0, 1, 1]), np.array([0, 1, 0]))[:2, :2] == [[1, 1], [0, 1]]``.
    """
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"pred shape {pred.shape} != gt shape {gt.shape}")
    keep = (gt >= 0) & (gt < n_classes)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gt.shape:
            raise ValueError(f"mask shape {mask.shape} != gt shape {gt.shape}")
        keep &= mask.astype(bool)
    p = pred[keep].astype(np.int64)
    g = gt[keep].astype(np.int64)
    if p.size and (p.min() < 0 or p.max() >= n_classes):
        raise ValueError(f"predicted classes must lie in [0, {n_classes}), got [{p.min()}, {p.max()}]")
    return np.bincount(n_classes * g + p, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def per_class_iou(conf: np.ndarray) -> np.ndarray:
    """Per-class IoU ``M[c,c] / (row_c + col_c - M[c,c])`` of a confusion matrix; ``nan`` where 0 / 0.

    Args:
        conf: ``(n, n)`` confusion matrix, rows = ground truth, columns = prediction.

    Returns:
        ``(n,)`` float64 IoU in [0, 1] (nan for classes absent from both ground truth and prediction).
    """
    conf = np.asarray(conf, dtype=np.float64)
    assert conf.ndim == 2 and conf.shape[0] == conf.shape[1], f"confusion matrix must be square, got {conf.shape}"
    tp = np.diag(conf)
    union = conf.sum(axis=1) + conf.sum(axis=0) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, tp / np.where(union > 0, union, 1.0), np.nan)


def mean_iou(conf: np.ndarray, n_semantic: int = N_SEMANTIC_CLASSES) -> float:
    """mIoU = ``nanmean(per_class_iou(conf)[:n_semantic])`` (Occ3D: classes 0..16, free excluded).

    Returns nan when every class is nan (an empty confusion matrix).
    """
    ious = per_class_iou(conf)[:n_semantic]
    if np.all(np.isnan(ious)):
        return float("nan")
    return float(np.nanmean(ious))


def occupied_recall(conf: np.ndarray, free_class: int = FREE_CLASS) -> np.ndarray:
    """Per GT class c (0..16), the fraction of its voxels predicted occupied with any label:
    ``1 - M[c, free] / sum_j M[c, j]`` (nan for a class absent from the GT). It separates a class lost to the
    geometry (predicted free) from one lost to the semantics (occupied, another label)."""
    conf = np.asarray(conf, dtype=np.float64)
    rows = conf.sum(axis=1)[:free_class]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(rows > 0, 1.0 - conf[:free_class, free_class] / rows, np.nan)


def geometric_iou(conf: np.ndarray, free_class: int = FREE_CLASS) -> float:
    """Occupied-vs-free IoU ``TP / (TP + FP + FN)`` from a confusion matrix (occupied = every class but free).

    ``TP = sum M[occ, occ]``, ``FN = sum M[occ, free]`` (occupied voxel predicted free),
    ``FP = sum M[free, occ]`` (free voxel predicted occupied). Returns nan if ``TP + FP + FN == 0``.
    """
    conf = np.asarray(conf, dtype=np.float64)
    occ = np.ones(conf.shape[0], dtype=bool)
    occ[free_class] = False
    tp = conf[np.ix_(occ, occ)].sum()
    fn = conf[occ, free_class].sum()
    fp = conf[free_class, occ].sum()
    denom = tp + fp + fn
    return float(tp / denom) if denom > 0 else float("nan")


def geometric_iou_from_density(
    density: np.ndarray, gt_semantics: np.ndarray, mask_camera: Optional[np.ndarray] = None, tau: float = 0.1
) -> float:
    """Geometric IoU of a density grid thresholded at tau against Occ3D labels (one or a batch of samples).

    Predicted occupied = ``density >= tau``; ground-truth occupied = ``semantics != 17``; within ``mask_camera``.
    Equivalent to :func:`geometric_iou` of the confusion matrix of the binary prediction.

    Args:
        density: ``(X, Y, Z)`` or ``(B, X, Y, Z)`` float in [0, 1] (numpy or torch; torch is moved to CPU).
        gt_semantics: same shape, uint8 Occ3D classes 0..17.
        mask_camera: same shape (optional).
        tau: density threshold (the paper: 0.1).
    """
    density = _to_numpy(density)
    pred = np.where(density >= tau, 0, FREE_CLASS)
    return geometric_iou(confusion_matrix(pred, _to_numpy(gt_semantics), None if mask_camera is None else _to_numpy(mask_camera)))


@dataclass
class OccupancyScores:
    """The Occ3D metrics of one evaluation (fractions in [0, 1]; the tables print them x100)."""

    per_class_iou: dict[str, float]
    """IoU per class name, classes 0..16 (nan when the class is neither in the GT nor predicted)."""
    miou: float
    geometric_iou: float
    n_voxels: int
    """Voxels scored (inside mask_camera)."""
    confusion: list[list[int]] = field(repr=False, default_factory=list)
    """The 18 x 18 confusion matrix (rows = GT, columns = prediction)."""
    occupied_recall: dict[str, float] = field(default_factory=dict)
    """Per class name (0..16): the fraction of its GT voxels predicted occupied (:func:`occupied_recall`)."""

    def to_dict(self) -> dict:
        """JSON-ready dict; nan becomes None."""
        def f(x: float):
            return None if x is None or (isinstance(x, float) and np.isnan(x)) else float(x)

        return {
            "miou": f(self.miou),
            "geometric_iou": f(self.geometric_iou),
            "per_class_iou": {k: f(v) for k, v in self.per_class_iou.items()},
            "n_voxels": int(self.n_voxels),
            "confusion": self.confusion,
            "occupied_recall": {k: f(v) for k, v in self.occupied_recall.items()},
        }


def scores_from_confusion(conf: np.ndarray) -> OccupancyScores:
    """All Occ3D metrics of an 18 x 18 confusion matrix."""
    conf = np.asarray(conf)
    if conf.shape != (N_CLASSES, N_CLASSES):
        raise ValueError(f"expected a {N_CLASSES}x{N_CLASSES} confusion matrix, got {conf.shape}")
    ious = per_class_iou(conf)
    recall = occupied_recall(conf)
    return OccupancyScores(
        per_class_iou={OCC3D_CLASS_NAMES[c]: float(ious[c]) for c in range(N_SEMANTIC_CLASSES)},
        miou=mean_iou(conf),
        geometric_iou=geometric_iou(conf),
        n_voxels=int(conf.sum()),
        confusion=conf.astype(np.int64).tolist(),
        occupied_recall={OCC3D_CLASS_NAMES[c]: float(recall[c]) for c in range(N_SEMANTIC_CLASSES)},
    )


class OccupancyAccumulator:
    """Sums per-sample confusion matrices over an evaluation set (Occ3D accumulates before computing).

    >>> acc = OccupancyAccumulator(); acc.add(pred, gt, mask_camera); acc.scores().miou
    """

    def __init__(self, n_classes: int = N_CLASSES) -> None:
        self.conf = np.zeros((n_classes, n_classes), dtype=np.int64)
        self.n_samples = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> None:
        self.conf += confusion_matrix(_to_numpy(pred), _to_numpy(gt), None if mask is None else _to_numpy(mask), self.conf.shape[0])
        self.n_samples += 1

    def scores(self) -> OccupancyScores:
        return scores_from_confusion(self.conf)


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)
