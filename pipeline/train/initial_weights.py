"""Where a run's model weights start: the density head's bias (``train.density_init``) or another run's checkpoint
(``train.init_from``)."""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Optional

import torch

from langocc.errors import ConfigError, DataError
from langocc.pipeline.formats.checkpoint import load_checkpoint

log = logging.getLogger(__name__)

__all__ = ["init_density_bias", "load_init_weights"]


def init_density_bias(model: torch.nn.Module, density: float) -> None:
    """Set the density head's output bias to ``logit(density)`` (ConfigError if the model has no such head).

    With the head's hidden layers at their random init the initial density is then close to ``density`` in every
    voxel (sigmoid(logit(p) + small)).
    """
    if not 0.0 < density < 1.0:
        raise ConfigError(f"train.density_init must be in (0, 1), got {density}")
    head = getattr(model, "density_head", None)
    last = None
    if head is not None:
        linears = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
        last = linears[-1] if linears else None
    if last is None or last.bias is None or last.out_features != 1:
        raise ConfigError("train.density_init: the model has no density_head ending in a Linear(., 1)")
    with torch.no_grad():
        last.bias.fill_(math.log(density / (1.0 - density)))


def load_init_weights(model: torch.nn.Module, path: Path, feature_space: Optional[dict] = None) -> None:
    """Start ``model`` from the model weights of the LangOcc checkpoint ``path`` (``train.init_from``). A missing or
    unreadable file, weights of another architecture or feature size, or a checkpoint whose language features live
    in another space (teacher, dimension, reducer) than ``feature_space`` is a one-line ConfigError naming the file."""
    try:
        state = load_checkpoint(path)
    except DataError as e:
        raise ConfigError(f"train.init_from: {e}") from None
    theirs = state.get("model_feature_space")
    if feature_space is not None and theirs is not None and theirs != feature_space:
        raise ConfigError(f"train.init_from: {path} predicts features in {theirs}, this run in {feature_space} "
                          f"(another teacher, dimension or reducer)")
    own, weights = model.state_dict(), state["model"]
    missing = sorted(set(own) - set(weights))
    extra = sorted(set(weights) - set(own))
    shape = sorted(k for k in set(own) & set(weights) if tuple(own[k].shape) != tuple(weights[k].shape))
    if missing or extra or shape:
        first = (f"missing {missing[0]}" if missing else f"unexpected {extra[0]}" if extra else
                 f"{shape[0]} has shape {tuple(weights[shape[0]].shape)}, the model {tuple(own[shape[0]].shape)}")
        raise ConfigError(f"train.init_from: {path} does not fit this model ({len(missing)} missing, {len(extra)} "
                          f"unexpected, {len(shape)} mismatched tensors; {first})")
    model.load_state_dict(weights)
    log.info("model weights from %s", path)
