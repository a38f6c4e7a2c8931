"""The training settings the config's types cannot check, verified before a run builds anything: each violation is
a one-line :class:`~langocc.errors.ConfigError` naming the key."""
from __future__ import annotations

from langocc.augmentation import check_bda_grid
from langocc.config import ExperimentConfig
from langocc.errors import ConfigError
from langocc.pipeline.train.batch import RAY_SOURCES

__all__ = ["check_train_config", "input_window"]


def check_train_config(cfg: ExperimentConfig) -> None:
    """ConfigError for a ``data`` / ``loss`` / ``train`` value out of its range (see the messages)."""
    dc, lc, tc = cfg.data, cfg.loss, cfg.train
    if dc.ray_source not in RAY_SOURCES:
        raise ConfigError(f"data.ray_source must be lidar or grid, got {dc.ray_source!r}")
    if lc.lidar_carving_weight < 0 or lc.carving_rays < 1:
        raise ConfigError(f"loss.lidar_carving_weight={lc.lidar_carving_weight} must be >= 0 and "
                          f"loss.carving_rays={lc.carving_rays} >= 1")
    if dc.num_input_frames < 1:
        raise ConfigError(f"data.num_input_frames must be >= 1 (1 = the current keyframe only), got "
                          f"{dc.num_input_frames}")
    a = dc.augment
    if a.ida_resize[0] > a.ida_resize[1] or a.ida_resize[0] <= -1.0 or a.ida_rotate_deg < 0:
        raise ConfigError(f"data.augment: ida_resize={list(a.ida_resize)} must be [lo, hi] with -1 < lo <= hi "
                          f"and ida_rotate_deg={a.ida_rotate_deg} >= 0")
    if a.bda_flip:
        check_bda_grid(cfg.grid.bounds)
    if dc.workers < 0 or dc.prefetch < 1:
        raise ConfigError(f"data.workers={dc.workers} must be >= 0 and data.prefetch={dc.prefetch} >= 1")
    if tc.batch_size < 1 or tc.log_every < 1 or tc.checkpoint_every < 1:
        raise ConfigError(f"train.batch_size={tc.batch_size}, train.log_every={tc.log_every} and "
                          f"train.checkpoint_every={tc.checkpoint_every} must be >= 1")
    if tc.max_steps is not None and tc.max_steps < 1:
        raise ConfigError(f"train.max_steps must be >= 1 (or null: train.epochs decides), got {tc.max_steps}")


def input_window(cfg: ExperimentConfig) -> int:
    """Frames either side of a sample's keyframe that its window streams: the rendering horizon, or the previous
    keyframes the encoder sees (``data.num_input_frames - 1``) if they reach further back."""
    return max(cfg.data.horizon, cfg.data.num_input_frames - 1)
