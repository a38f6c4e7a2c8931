"""Feature-distillation losses between rendered and teacher features (and the RGB baseline loss).

All losses take ``(pred [R, C], target [R, C], ray_weight [R]) -> scalar`` and average over **all** R rays (rays
with ``ray_weight = 0`` contribute 0 but still count in the mean, as in the authors' code).

The rendered language features are **L2-normalised before the loss** (``normalize_pred=True``, as in the
paper); the teacher features are used as given (they are L2-normalised per pixel by the feature extractor).
Rays with zero total rendering weight (``opacity == 0``, e.g. rays that never enter the grid) get no loss: use
:func:`ray_weights_from_opacity`.

* ``cos_guided_mse`` (the paper's Cosine Similarity Guided MSE):
  ``w_r = 2 (1 - cos(pred_r, target_r)) * ray_weight_r`` (stop-gradient), loss ``= mean_r w_r sum_d (pred - target)^2``.
* ``mse``: ``mean_r ray_weight_r sum_d (pred - target)^2``.
* ``cosine``: ``mean_r ray_weight_r (1 - cos(pred_r, target_r))``.
* ``rgb_l1`` (the authors' RGB geometry baseline, colour in [0, 1], no normalisation):
  ``mean_r ray_weight_r mean_c |pred - target|`` (mmdet's ``L1Loss`` with the ray weights).
* ``rgb_mse`` (geometry baseline, colour in [0, 1], no normalisation): ``mean_r ray_weight_r mean_c (pred - target)^2``.

:func:`carving_bce` is the optional LiDAR space-carving term on the density volume (``loss.lidar_carving_weight``),
:func:`depth_distribution_bce` the optional LiDAR depth term on the LSS depth distribution
(``loss.depth_supervision_weight``).
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

__all__ = ["cos_guided_mse", "mse", "cosine", "rgb_l1", "rgb_mse", "LOSSES", "RGB_LOSSES", "get_loss",
           "ray_weights_from_opacity", "carving_bce", "depth_distribution_bce"]

_EPS = 1e-6


def _check(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor) -> None:
    if pred.ndim != 2 or pred.shape != target.shape:
        raise ValueError(f"pred and target must both be [R, C], got {tuple(pred.shape)} and {tuple(target.shape)}")
    if ray_weight.shape != pred.shape[:1]:
        raise ValueError(f"ray_weight must be [R]={pred.shape[0]}, got {tuple(ray_weight.shape)}")


def ray_weights_from_opacity(opacity: torch.Tensor) -> torch.Tensor:
    """Per-ray loss weights: 1 where the ray has any rendering weight (``opacity > 0``), else 0 (no gradient)."""
    return (opacity.detach() > 0).to(opacity.dtype)


def cos_guided_mse(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor,
                   normalize_pred: bool = True) -> torch.Tensor:
    """Cosine-similarity-guided MSE: ``mean_r sg[2 (1 - cos(p_r, g_r)) w_r] * ||p_r - g_r||^2``.

    Example: pred = target -> 0; pred = -target (both unit) -> mean(2 * 2 * 4) = 16.
    """
    _check(pred, target, ray_weight)
    if normalize_pred:
        pred = F.normalize(pred, dim=-1, eps=_EPS)
    with torch.no_grad():
        guide = 2.0 * (1.0 - F.cosine_similarity(pred, target, dim=-1, eps=_EPS)) * ray_weight
    return (guide * ((pred - target) ** 2).sum(dim=-1)).mean()


def mse(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor, normalize_pred: bool = True) -> torch.Tensor:
    """``mean_r w_r ||p_r - g_r||^2`` (p L2-normalised by default)."""
    _check(pred, target, ray_weight)
    if normalize_pred:
        pred = F.normalize(pred, dim=-1, eps=_EPS)
    return (ray_weight * ((pred - target) ** 2).sum(dim=-1)).mean()


def cosine(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor, normalize_pred: bool = True) -> torch.Tensor:
    """``mean_r w_r (1 - cos(p_r, g_r))`` (normalisation does not change the cosine; kept for a uniform API)."""
    _check(pred, target, ray_weight)
    return (ray_weight * (1.0 - F.cosine_similarity(pred, target, dim=-1, eps=_EPS))).mean()


def rgb_mse(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor, normalize_pred: bool = False) -> torch.Tensor:
    """Photometric baseline: ``mean_r w_r mean_c (rgb_r - target_r)^2`` (colours in [0, 1], never normalised)."""
    _check(pred, target, ray_weight)
    if normalize_pred:
        raise ValueError("rgb_mse compares colours; normalize_pred must be False")
    return (ray_weight * ((pred - target) ** 2).mean(dim=-1)).mean()


def rgb_l1(pred: torch.Tensor, target: torch.Tensor, ray_weight: torch.Tensor, normalize_pred: bool = False) -> torch.Tensor:
    """The authors' photometric baseline: ``mean_r w_r mean_c |rgb_r - target_r|`` (colours, never normalised)."""
    _check(pred, target, ray_weight)
    if normalize_pred:
        raise ValueError("rgb_l1 compares colours; normalize_pred must be False")
    return (ray_weight * (pred - target).abs().mean(dim=-1)).mean()


LOSSES: dict[str, Callable[..., torch.Tensor]] = {
    "cos_guided_mse": cos_guided_mse,
    "mse": mse,
    "cosine": cosine,
    "rgb_l1": rgb_l1,
    "rgb_mse": rgb_mse,
}

RGB_LOSSES = ("rgb_l1", "rgb_mse")
"""The losses that compare rendered colours with pixel colours (``model.rgb_head``)."""


def carving_bce(density: torch.Tensor, labels: torch.Tensor, balance: bool = False) -> torch.Tensor:
    """``mean_{v: y_v >= 0} -[y_v log p_v + (1 - y_v) log(1 - p_v)]``: binary cross-entropy of the density volume
    ``p`` [..., X, Y, Z] in [0, 1] (clamped to [1e-6, 1 - 1e-6]) against carving labels ``y`` of the same shape
    (1 occupied, 0 free, -1 unknown: no loss, :mod:`langocc.lidar_carving`); 0 when nothing is labelled.

    ``balance``: ``1/2 mean_{y_v = 1} -log p_v + 1/2 mean_{y_v = 0} -log(1 - p_v)``, the occupied and the free
    voxels weighted equally whatever their counts (a class missing from the labels drops out, its half with it).
    The beams carve far more free voxels than their returns mark occupied, so the plain mean is dominated by free
    space."""
    known = labels >= 0
    if not bool(known.any()):
        return density.sum() * 0.0
    p = density[known].clamp(1e-6, 1 - 1e-6)
    y = labels[known].to(p.dtype)
    if not balance:
        return torch.nn.functional.binary_cross_entropy(p, y)
    occ = y > 0.5
    terms = [-torch.log(p[occ]).mean()] if bool(occ.any()) else []
    terms += [-torch.log1p(-p[~occ]).mean()] if bool((~occ).any()) else []
    return torch.stack(terms).mean()


def depth_distribution_bce(depth_prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BEVDepth's depth loss: ``sum_{c: k_c >= 0} sum_d BCE(p_{c,d}, [d = k_c]) / max(1, #{c: k_c >= 0})``.

    ``depth_prob`` [..., D, h, w]: the LSS depth distribution (softmax over D, clamped to [1e-6, 1 - 1e-6]);
    ``target`` [..., h, w]: each cell's LiDAR depth bin, -1 where no return fell
    (:func:`langocc.depth_supervision.depth_bin_targets`). The per-cell BCE is summed over the bins and averaged
    over the cells that have a target; 0 (with a graph) when none has."""
    p = depth_prob.movedim(-3, -1).reshape(-1, depth_prob.shape[-3])  # (cells, D)
    k = target.reshape(-1).long()
    valid = k >= 0
    if not bool(valid.any()):
        return depth_prob.sum() * 0.0
    p = p[valid].float().clamp(1e-6, 1 - 1e-6)
    onehot = torch.nn.functional.one_hot(k[valid], p.shape[1]).to(p.dtype)
    return torch.nn.functional.binary_cross_entropy(p, onehot, reduction="sum") / valid.sum()


def get_loss(name: str) -> Callable[..., torch.Tensor]:
    """The loss function registered under ``name`` (ValueError listing the known names otherwise)."""
    try:
        return LOSSES[name]
    except KeyError:
        raise ValueError(f"unknown loss {name!r} (known: {', '.join(sorted(LOSSES))})") from None
