"""Pictures of evaluation results (PNG, matplotlib Agg): semantic BEV, feature PCA, tau sweep, query heatmaps.

Every function takes plain arrays and a path, writes the PNG atomically and returns the path.
"""
from langocc.pipeline.viz._io import save_figure
from langocc.pipeline.viz.bev import bev_labels, save_semantic_bev
from langocc.pipeline.viz.heatmap import bev_similarity, save_query_bev, save_query_perspective
from langocc.pipeline.viz.pca import pca_rgb, save_feature_pca
from langocc.pipeline.viz.sweep import save_tau_sweep

__all__ = [
    "save_figure",
    "bev_labels",
    "save_semantic_bev",
    "bev_similarity",
    "save_query_bev",
    "save_query_perspective",
    "pca_rgb",
    "save_feature_pca",
    "save_tau_sweep",
]
