"""The training objective, one function per term; :meth:`.trainer.Trainer.loss_of` adds them up:

    loss = loss.weight * rendering_distillation + loss.lidar_carving_weight * lidar_carving
           + loss.depth_supervision_weight * lidar_depth                                  (the last two when > 0)

* :func:`rendering_distillation`: ``mean_b D(F_b, T_b, w_b)``, the feature loss ``D`` = ``loss.name``
  (:mod:`langocc.losses`) between each sample's rendered features ``F_b`` [R, L] (with ``model.rgb_head``: the
  rendered SH coefficients turned into colours along the rays) and its teacher targets ``T_b``, with ray weights
  ``w_b`` = 1 where the ray met the volume (:func:`langocc.losses.ray_weights_from_opacity`), else 0.
* :func:`lidar_carving`: :func:`langocc.losses.carving_bce` of the density volume against the batch's carving
  labels (``Batch.occupancy_target``; :mod:`langocc.lidar_carving`).
* :func:`lidar_depth`: :func:`langocc.losses.depth_distribution_bce` of the current keyframe's LSS depth
  distributions against their LiDAR depth bins (``Batch.depth_target``; :mod:`langocc.depth_supervision`).
"""
from __future__ import annotations

import functools
from typing import Callable, Optional, Sequence

import torch

from langocc.config import LossConfig
from langocc.losses import RGB_LOSSES, carving_bce, depth_distribution_bce, get_loss, ray_weights_from_opacity
from langocc.rendering import RenderResult

__all__ = ["feature_loss", "render_target", "rendering_distillation", "lidar_carving", "lidar_depth"]


def feature_loss(loss: LossConfig) -> Callable[..., torch.Tensor]:
    """``D(pred [R, C], target [R, C], ray_weight [R]) -> scalar``: ``loss.name`` with ``loss.normalize_pred``
    (rgb_l1 / rgb_mse compare colours and are never normalised)."""
    fn = get_loss(loss.name)
    return fn if loss.name in RGB_LOSSES else functools.partial(fn, normalize_pred=loss.normalize_pred)


def render_target(loss: LossConfig) -> str:
    """What the rays' targets are: ``rgb`` (pixel colours) for rgb_l1 / rgb_mse, else ``features`` (teacher
    features)."""
    return "rgb" if loss.name in RGB_LOSSES else "features"


def rendering_distillation(results: Sequence[RenderResult], targets: torch.Tensor, loss_fn: Callable,
                           to_rgb: Optional[Callable[[torch.Tensor, int], torch.Tensor]] = None) -> torch.Tensor:
    """``mean_b loss_fn(F_b, T_b, w_b)`` over the batch: ``results[b]`` the render of sample b's rays (features
    ``F_b`` [R, C], opacity [R]), ``targets`` [B, R, L]; ``to_rgb(F_b, b)`` maps rendered SH coefficients to
    colours (``model.rgb_head``)."""
    losses = []
    for b, rr in enumerate(results):
        pred = rr.features if to_rgb is None else to_rgb(rr.features, b)
        losses.append(loss_fn(pred, targets[b], ray_weights_from_opacity(rr.opacity)))
    return torch.stack(losses).mean()


def lidar_carving(density: torch.Tensor, labels: torch.Tensor, balance: bool = False) -> torch.Tensor:
    """``carving_bce(V_sigma, Y)``: density [B, X, Y, Z] in [0, 1] against carving labels [B, X, Y, Z] (1 occupied,
    0 free, -1 unknown); ``balance`` (``loss.carving_balance``) weighs occupied and free voxels equally."""
    return carving_bce(density, labels, balance=balance)


def lidar_depth(depth_prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``depth_distribution_bce(P, k)``: depth distributions [B, N, D, h, w] against LiDAR depth bins [B, N, h, w]
    (-1 where no return fell); a one-line error when the depth map and the targets disagree in size."""
    if tuple(depth_prob.shape[-2:]) != tuple(target.shape[-2:]) or depth_prob.shape[:2] != target.shape[:2]:
        raise ValueError(f"depth targets {tuple(target.shape)} do not match the depth distributions "
                         f"{tuple(depth_prob.shape)} (model.feature_stride and model.image_size must give the map)")
    return depth_distribution_bce(depth_prob, target)
