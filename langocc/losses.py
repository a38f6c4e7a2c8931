"""Feature-distillation losses between rendered and teacher features (and the RGB baseline loss).

All losses take ``(pred [R, C], target [R, C], ray_weight [R]) -> scalar`` and average over **all** R rays (rays
with ``ray_weight = 0`` contribute 0 but still count in the mean, as in the anchor's implementation).

The rendered language features are **L2-normalised before the loss** (``normalize_pred=True``, as in the
anchor); the teacher features are used as given (they are L2-normalised per pixel by the feature extractor).
Rays with zero total rendering weight (``opacity == 0``, e.g. rays that never enter the grid) get no loss: use
:func:`ray_weights_from_opacity`.

* ``cos_guided_mse`` (the paper's Cosine Similarity Guided MSE):
  ``w_r = 2 (1 - cos(pred_r, target_r)) * ray_weight_r`` (stop-gradient), loss ``= mean_r w_r sum_d (pred - target)^2``.
* ``mse``: ``mean_r ray_weight_r sum_d (pred - target)^2``.
* ``cosine``: ``mean_r ray_weight_r (1 - cos(pred_r, target_r))``.
* ``rgb_mse`` (geometry baseline, colour in [0, 1], no normalisation): ``mean_r ray_weight_r mean_c (pred - target)^2``.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn.functional as F

__all__ = ["cos_guided_mse", "mse", "cosine", "rgb_mse", "LOSSES", "get_loss", "ray_weights_from_opacity"]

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


LOSSES: dict[str, Callable[..., torch.Tensor]] = {
    "cos_guided_mse": cos_guided_mse,
    "mse": mse,
    "cosine": cosine,
    "rgb_mse": rgb_mse,
}


def lidar_depth_l1(depth: torch.Tensor, opacity: torch.Tensor, distance: torch.Tensor, far: float) -> torch.Tensor:
    """Relative L1 of the rendered depth to the LiDAR distance, the transmitted rest ending at ``far``:
    ``mean_{r: d_r finite, d_r > 0} |D_r + (1 - O_r) far - d_r| / d_r`` with ``D_r = sum_i w_i t_i`` (unnormalised
    expected depth) and ``O_r = sum_i w_i``; 0 when no ray has a LiDAR distance.

    Example: an opaque ray (O = 1) with D = 11 at d = 10 -> 0.1; a transparent one (O = 0) at d = far -> 0.
    """
    if not (depth.shape == opacity.shape == distance.shape):
        raise ValueError(f"depth {tuple(depth.shape)}, opacity {tuple(opacity.shape)} and distance "
                         f"{tuple(distance.shape)} must have the same shape")
    ok = torch.isfinite(distance) & (distance > 0)
    if not bool(ok.any()):
        return depth.sum() * 0.0
    d = distance[ok]
    return ((depth[ok] + (1.0 - opacity[ok]) * far - d).abs() / d).mean()


def lidar_occupancy_points(origins: torch.Tensor, directions: torch.Tensor, distance: torch.Tensor, *, near: float,
                           n_free: int, behind: float, margin: float,
                           generator: Optional[torch.Generator] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Where a LiDAR ray says the volume is occupied and where it says it is free.

    For every ray ``r`` with a finite distance ``d_r > near + margin`` (origin ``o_r``, unit direction ``u_r``):
    the occupied point ``o_r + (d_r + behind) u_r`` (just behind the return, inside the surface) and ``n_free`` free
    points ``o_r + s u_r``, ``s ~ U(near, d_r - margin)`` (the air the beam crossed, kept ``margin`` in front of the
    surface). Returns (occupied [R', 3], free [R' n_free, 3]).
    """
    ok = torch.isfinite(distance) & (distance > near + margin)
    o, u, d = origins[ok], directions[ok], distance[ok]
    occupied = o + (d + behind)[:, None] * u
    t = torch.rand(len(d), n_free, generator=generator, device=d.device, dtype=d.dtype)
    s = near + t * (d - margin - near)[:, None]
    free = (o[:, None, :] + s[..., None] * u[:, None, :]).reshape(-1, 3)
    return occupied, free


def occupancy_bce(p_occupied: torch.Tensor, p_free: torch.Tensor) -> torch.Tensor:
    """``mean_i -log p(x_i) + mean_j -log (1 - p(y_j))``: density ``p`` in [0, 1] at occupied points ``x`` and free
    points ``y`` (clamped to [1e-6, 1 - 1e-6]); an empty set contributes 0."""
    eps = 1e-6
    terms = [p_occupied.new_zeros(())]
    if p_occupied.numel():
        terms.append(-torch.log(p_occupied.clamp(eps, 1 - eps)).mean())
    if p_free.numel():
        terms.append(-torch.log1p(-p_free.clamp(eps, 1 - eps)).mean())
    return torch.stack(terms).sum()


def carving_bce(density: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``mean_{v: y_v >= 0} -[y_v log p_v + (1 - y_v) log(1 - p_v)]``: binary cross-entropy of the density volume
    ``p`` [..., X, Y, Z] in [0, 1] (clamped to [1e-6, 1 - 1e-6]) against carving labels ``y`` of the same shape
    (1 occupied, 0 free, -1 unknown: no loss, :mod:`langocc.lidar_carving`); 0 when nothing is labelled."""
    known = labels >= 0
    if not bool(known.any()):
        return density.sum() * 0.0
    p = density[known].clamp(1e-6, 1 - 1e-6)
    return torch.nn.functional.binary_cross_entropy(p, labels[known].to(p.dtype))


def region_balance_weights(target: torch.Tensor, balance: float) -> torch.Tensor:
    """The region-balanced cell weights of teacher maps ``t`` [M, L, h, w], [M, h * w]:
    ``w_{m, c} = 1 / n_{m, c}`` with ``n_{m, c} = |{c' in map m valid : cos(t_{m, c}, t_{m, c'}) >= kappa}|`` (the
    valid cells whose teacher feature is that cell's, ``c`` itself included) for a valid cell (teacher feature not
    zero), 0 otherwise; ``kappa = balance`` in (0, 1]. Teacher features only (no labels), no gradient.

    One map at a time (an hw x hw similarity matrix, not M of them): ``M * (hw)^2 * L`` multiply-adds, the part of
    :func:`image_distill_cosine` that depends on the teacher alone, so a caller that sees one keyframe's maps again
    can compute it once and pass it as ``weights``."""
    if target.ndim != 4:
        raise ValueError(f"target must be [M, L, h, w], got {tuple(target.shape)}")
    if not 0.0 < balance <= 1.0:
        raise ValueError(f"balance must be a cosine threshold in (0, 1], got {balance}")
    with torch.no_grad():
        target = target.float()
        valid = (target.abs().sum(dim=1) > 0).flatten(1)  # (M, hw)
        t = F.normalize(target.flatten(2), dim=1, eps=1e-8)  # (M, L, hw)
        counts = torch.stack([((t[m].T @ t[m] >= balance) & valid[m][None, :]).sum(dim=1) for m in range(len(t))])
        return torch.where(valid, 1.0 / counts.clamp(min=1).float(), torch.zeros(()))


def image_distill_cosine(pred: torch.Tensor, target: torch.Tensor, balance: float = 0.0,
                         weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``mean_{m, c} (1 - cos(up(pred)_{m, c}, t_{m, c}))``: cosine distance between a 2D head's feature maps ``pred``
    [M, L, h', w'] and teacher maps ``t`` [M, L, h, w] over the teacher's cells c, after bilinear resampling of the
    prediction to the teacher's grid (``up``; both maps cover the whole image, align_corners=False). Cells whose
    teacher feature is zero are left out; 0 when none is left.

    ``balance = kappa > 0`` weighs every region of one map alike instead of every cell:
    ``sum_{m, c} w_{m, c} (1 - cos_{m, c}) / sum_{m, c} w_{m, c}`` with the weights of
    :func:`region_balance_weights` (``w = 1 / n``, ``n`` the cells of the map whose teacher feature is that cell's):
    a lamp post's few cells then count as much as the road's many. ``weights`` [M, h * w] are those weights computed
    beforehand for these teacher maps and this ``kappa`` (a cache); they are not checked against ``target``."""
    if pred.ndim != 4 or target.ndim != 4 or pred.shape[:2] != target.shape[:2]:
        raise ValueError(f"pred [M, L, h, w] and target [M, L, h, w] must agree in M and L, got {tuple(pred.shape)} "
                         f"and {tuple(target.shape)}")
    if not 0.0 <= balance <= 1.0:
        raise ValueError(f"balance must be a cosine threshold in [0, 1] (0 = off), got {balance}")
    M, h, w = target.shape[0], target.shape[2], target.shape[3]
    if weights is not None and (balance <= 0.0 or tuple(weights.shape) != (M, h * w)):
        raise ValueError(f"weights must be [M, h * w] = {[M, h * w]} region weights for a balance > 0, got "
                         f"{list(weights.shape)} with balance {balance}")
    if pred.shape[-2:] != target.shape[-2:]:
        pred = F.interpolate(pred, size=target.shape[-2:], mode="bilinear", align_corners=False)
    target = target.to(pred.dtype)
    cos = F.cosine_similarity(pred, target, dim=1, eps=1e-8)  # (M, h, w)
    valid = target.abs().sum(dim=1) > 0
    if not bool(valid.any()):
        return pred.sum() * 0.0
    if balance <= 0.0:
        return (1.0 - cos[valid]).mean()
    if weights is None:
        weights = region_balance_weights(target, balance)
    weights = weights.to(device=pred.device, dtype=pred.dtype)
    return ((1.0 - cos.flatten(1)) * weights).sum() / weights.sum()


def get_loss(name: str) -> Callable[..., torch.Tensor]:
    """The loss function registered under ``name`` (ValueError listing the known names otherwise)."""
    try:
        return LOSSES[name]
    except KeyError:
        raise ValueError(f"unknown loss {name!r} (known: {', '.join(sorted(LOSSES))})") from None
