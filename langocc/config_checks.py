"""The value ranges of the config's numeric fields, checked when a config is loaded (:func:`langocc.config.load_config`).

:data:`RANGES` gives every ``int`` / ``float`` field (every element of a tuple field) the interval its value must
lie in; :data:`RELATIONS` the rules between values (a bound's lo < hi, ``render.near < render.far``,
``train.min_lr <= train.lr``). A value outside is a :class:`~langocc.errors.ConfigError` naming the key, the value
and the range, e.g. ``train.lr=-1.0 is out of range: must be > 0``. ``None`` (an unset Optional field) is always
allowed. The types are checked before, by :func:`langocc.config.load_config` itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional

from langocc.errors import ConfigError

__all__ = ["Range", "RANGES", "RELATIONS", "check_ranges"]


@dataclass(frozen=True)
class Range:
    """The interval ``lo <(=) v <(=) hi`` (an end of None is unbounded; ``open`` ends exclude the end value)."""

    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        if self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi)):
            return False
        return True

    def text(self) -> str:
        """``>= 1``, ``> 0``, ``in [0, 1)``, ... ."""
        lo = None if self.lo is None else f"{'>' if self.lo_open else '>='} {self.lo:g}"
        hi = None if self.hi is None else f"{'<' if self.hi_open else '<='} {self.hi:g}"
        if lo and hi:
            return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        return lo or hi or "finite"


AT_LEAST_1 = Range(lo=1)
NON_NEGATIVE = Range(lo=0)
POSITIVE = Range(lo=0, lo_open=True)
FRACTION = Range(lo=0, hi=1)

RANGES: dict[str, Range] = {
    "grid.bounds": Range(),
    "grid.shape": AT_LEAST_1,
    "model.image_size": Range(lo=32),
    "model.neck_channels": AT_LEAST_1,
    "model.feature_stride": Range(lo=1, hi=32),
    "model.depth_bins": POSITIVE,
    "model.lift_channels": AT_LEAST_1,
    "model.depth_aspp_channels": NON_NEGATIVE,
    "model.decoder_channels": AT_LEAST_1,
    "model.decoder_out": AT_LEAST_1,
    "model.head_hidden": AT_LEAST_1,
    "model.head_layers": NON_NEGATIVE,
    "model.feature_dim": AT_LEAST_1,
    "model.sh_degree": Range(lo=0, hi=3),
    "render.near": NON_NEGATIVE,
    "render.far": POSITIVE,
    "render.n_samples": AT_LEAST_1,
    "render.importance_samples": NON_NEGATIVE,
    "render.density_scale": POSITIVE,
    "render.early_stop_eps": Range(lo=0, hi=1, hi_open=True),
    "loss.weight": NON_NEGATIVE,
    "loss.lidar_carving_weight": NON_NEGATIVE,
    "loss.depth_supervision_weight": NON_NEGATIVE,
    "loss.carving_rays": AT_LEAST_1,
    "loss.carving_pixel_stride": NON_NEGATIVE,
    "data.augment.ida_resize": Range(lo=-1, lo_open=True),
    "data.augment.ida_rotate_deg": Range(lo=0, hi=180),
    "data.horizon": NON_NEGATIVE,
    "data.rays_per_sample": AT_LEAST_1,
    "data.rays_per_sample_reduced": AT_LEAST_1,
    "data.shuffle_buffer": AT_LEAST_1,
    "data.num_input_frames": AT_LEAST_1,
    "data.workers": NON_NEGATIVE,
    "data.prefetch": AT_LEAST_1,
    "train.epochs": AT_LEAST_1,
    "train.max_steps": AT_LEAST_1,
    "train.batch_size": AT_LEAST_1,
    "train.lr": POSITIVE,
    "train.weight_decay": NON_NEGATIVE,
    "train.warmup_steps": NON_NEGATIVE,
    "train.min_lr": NON_NEGATIVE,
    "train.grad_clip": POSITIVE,
    "train.ema_decay": Range(lo=0, hi=1, hi_open=True),
    "train.seed": NON_NEGATIVE,
    "train.checkpoint_every": AT_LEAST_1,
    "train.log_every": AT_LEAST_1,
    "train.num_threads": AT_LEAST_1,
    "train.hold_steps": NON_NEGATIVE,
    "train.warmup_ratio": Range(lo=0, hi=1, lo_open=True),
    "train.hold_epochs": NON_NEGATIVE,
    "train.keep_checkpoints": AT_LEAST_1,
    "train.density_init": Range(lo=0, hi=1, lo_open=True, hi_open=True),
    "train.tensorboard_image_every": NON_NEGATIVE,
}
"""Dotted key -> the range of its value (of each element for a tuple field)."""


def _get(cfg: Any, key: str) -> Any:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _axes_increase(bounds) -> bool:
    return all(bounds[i] < bounds[i + 3] for i in range(3))


RELATIONS: list[tuple[tuple[str, ...], Callable[..., bool], str]] = [
    (("grid.bounds",), _axes_increase, "[x_min, y_min, z_min, x_max, y_max, z_max] with each min < its max"),
    (("model.depth_bins",), lambda d: d[0] < d[1] and d[2] <= d[1] - d[0],
     "[min, max, step] with 0 < min < max and 0 < step <= max - min"),
    (("data.augment.ida_resize",), lambda r: r[0] <= r[1], "[lo, hi] with -1 < lo <= hi"),
    (("render.near", "render.far"), lambda near, far: near < far, "render.near < render.far"),
    (("train.min_lr", "train.lr"), lambda min_lr, lr: min_lr <= lr, "train.min_lr <= train.lr"),
    (("model.temporal_stereo", "data.num_input_frames"), lambda stereo, frames: not stereo or frames >= 2,
     "data.num_input_frames >= 2 with model.temporal_stereo (the previous keyframe to match)"),
    (("model.stereo_reference_frame", "model.temporal_stereo", "data.num_input_frames"),
     lambda ref, stereo, frames: not ref or (stereo and frames >= 3),
     "model.temporal_stereo and data.num_input_frames >= 3 with model.stereo_reference_frame (the oldest keyframe "
     "is the stereo reference only)"),
]
"""(keys, predicate over their values, what must hold): rules between values, checked after :data:`RANGES`."""


def _show(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    return f"[{', '.join(f'{x:g}' for x in v)}]" if isinstance(v, tuple) else f"{v:g}"


def check_ranges(cfg: Any, where: str = "config") -> Any:
    """``cfg`` itself when every value lies in its range (:data:`RANGES`, :data:`RELATIONS`); else a one-line
    ConfigError naming ``where``, the key, its value and the range."""
    for key, rng in RANGES.items():
        value = _get(cfg, key)
        if value is None:
            continue
        items = value if isinstance(value, tuple) else (value,)
        if not all(rng.holds(float(v)) for v in items):
            each = "each value " if isinstance(value, tuple) else ""
            raise ConfigError(f"{where}: {key}={_show(value)} is out of range: {each}must be {rng.text()}")
    for keys, holds, rule in RELATIONS:
        values = [_get(cfg, k) for k in keys]
        if any(v is None for v in values) or holds(*values):
            continue
        shown = ", ".join(f"{k}={_show(v)}" for k, v in zip(keys, values))
        raise ConfigError(f"{where}: {shown} is out of range: must be {rule}")
    return cfg
