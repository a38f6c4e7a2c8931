"""Which config changes ``--resume`` accepts: a checkpoint continues only under the config it was written with, up
to the stopping and bookkeeping keys of :data:`RESUMABLE_CHANGES`, and with the same number of processes."""
from __future__ import annotations

from pathlib import Path

from langocc.config import ExperimentConfig, config_from_dict, config_to_dict
from langocc.errors import ConfigError

__all__ = ["RESUMABLE_CHANGES", "changed_keys", "check_resumable"]

RESUMABLE_CHANGES = ("train.max_steps", "train.epochs", "train.checkpoint_every", "train.log_every",
                     "train.keep_checkpoints", "train.num_threads", "train.device", "data.workers", "data.prefetch",
                     "train.tensorboard", "train.tensorboard_image_every")
"""Config keys that may differ between a checkpoint and the ``--resume`` invocation (bookkeeping / stopping, and how
samples are built, which does not change them)."""


def changed_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts (a key missing on one side counts as differing)."""
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += changed_keys(va, vb, key + ".")
        elif va != vb:
            out.append(key)
    return out


def check_resumable(state: dict, cfg: ExperimentConfig, world_size: int, path: Path) -> None:
    """ConfigError unless the checkpoint ``state`` (read from ``path``) continues under ``cfg`` with ``world_size``
    processes. The saved config goes through the dataclasses first, so a field the checkpoint's config lacks
    counts as its default."""
    saved = config_to_dict(config_from_dict(state["config"]))
    diff = [k for k in changed_keys(saved, config_to_dict(cfg)) if k not in RESUMABLE_CHANGES]
    if diff:
        raise ConfigError(f"{path}: --resume with a different config ({', '.join(diff[:6])}); "
                          f"use the run's config.yaml or a new --out")
    if state.get("world_size", 1) != world_size:
        raise ConfigError(f"{path}: written by {state.get('world_size')} process(es), resuming with "
                          f"{world_size}; the data order would change")
