"""The training settings the config's types cannot check, verified before a run builds anything: each violation is
a one-line :class:`~langocc.errors.ConfigError` naming the key."""
from __future__ import annotations

from langocc.augmentation import check_bda_grid
from langocc.config import ExperimentConfig
from langocc.errors import ConfigError
from langocc.model.heads import HEAD_ACTIVATIONS
from langocc.pipeline.train.batch import RAY_FILTERS, RAY_SOURCES
from langocc.rendering.sampling import LOOKUPS, SAMPLERS
from langocc.rgb_baseline import RGB_RENDERS

from .ema import EMA_RAMPS
from .schedule import LR_SCHEDULES

__all__ = ["check_train_config", "input_window"]


def check_train_config(cfg: ExperimentConfig) -> None:
    """ConfigError for a ``data`` / ``loss`` / ``train`` value out of its range (see the messages)."""
    dc, lc, tc = cfg.data, cfg.loss, cfg.train
    if dc.ray_source not in RAY_SOURCES:
        raise ConfigError(f"data.ray_source must be lidar or grid, got {dc.ray_source!r}")
    for key, value, allowed in (("data.ray_filter", dc.ray_filter, RAY_FILTERS),
                                ("render.sampler", cfg.render.sampler, SAMPLERS),
                                ("grid.lookup", cfg.grid.lookup, LOOKUPS),
                                ("model.head_activation", cfg.model.head_activation, HEAD_ACTIVATIONS),
                                ("train.lr_schedule", tc.lr_schedule, LR_SCHEDULES),
                                ("train.ema_ramp", tc.ema_ramp, EMA_RAMPS),
                                ("model.rgb_render", cfg.model.rgb_render, RGB_RENDERS)):
        if value not in allowed:
            raise ConfigError(f"{key} must be one of {', '.join(allowed)}, got {value!r}")
    if cfg.render.sampler == "proposal" and (cfg.render.n_samples < 2 or cfg.render.importance_samples < 2):
        raise ConfigError(f"render.sampler=proposal needs render.n_samples >= 2 (coarse) and "
                          f"render.importance_samples >= 2 (rendered), got {cfg.render.n_samples} and "
                          f"{cfg.render.importance_samples}")
    if dc.rays_per_sample_reduced is not None and dc.rays_per_sample_reduced < 1:
        raise ConfigError(f"data.rays_per_sample_reduced must be >= 1 (or null), got {dc.rays_per_sample_reduced}")
    if lc.lidar_carving_weight < 0 or lc.carving_rays < 1:
        raise ConfigError(f"loss.lidar_carving_weight={lc.lidar_carving_weight} must be >= 0 and "
                          f"loss.carving_rays={lc.carving_rays} >= 1")
    if lc.depth_supervision_weight < 0:
        raise ConfigError(f"loss.depth_supervision_weight={lc.depth_supervision_weight} must be >= 0")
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
