"""Evaluation metrics: Occ3D semantic occupancy (per-class IoU, mIoU, geometric IoU) and POP-3D retrieval AP.

Pure functions over numpy arrays; see :mod:`langocc.metrics.occupancy` and :mod:`langocc.metrics.retrieval`.
"""
from langocc.metrics.occupancy import (
    FREE_CLASS,
    N_CLASSES,
    N_SEMANTIC_CLASSES,
    OCC3D_CLASS_NAMES,
    OccupancyAccumulator,
    OccupancyScores,
    confusion_matrix,
    geometric_iou,
    geometric_iou_from_density,
    mean_iou,
    occupied_recall,
    per_class_iou,
    scores_from_confusion,
)
from langocc.metrics.retrieval import (
    QueryAP,
    RetrievalScores,
    average_precision,
    map_by_size,
    mean_average_precision,
    points_in_grid,
    query_ap,
    retrieval_scores,
    similarity_to_score,
)

__all__ = [
    "FREE_CLASS",
    "N_CLASSES",
    "N_SEMANTIC_CLASSES",
    "OCC3D_CLASS_NAMES",
    "OccupancyAccumulator",
    "OccupancyScores",
    "confusion_matrix",
    "geometric_iou",
    "geometric_iou_from_density",
    "mean_iou",
    "occupied_recall",
    "per_class_iou",
    "scores_from_confusion",
    "QueryAP",
    "RetrievalScores",
    "average_precision",
    "map_by_size",
    "mean_average_precision",
    "points_in_grid",
    "query_ap",
    "retrieval_scores",
    "similarity_to_score",
]
