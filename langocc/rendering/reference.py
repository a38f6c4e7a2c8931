"""Dense reference volume renderer: every sample, every channel, ``F.grid_sample`` for the lookups.

Plain and obviously correct; the fast path (:mod:`langocc.rendering.fast`) is tested against it.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from langocc.config import GridConfig
from langocc.rendering.result import RenderResult
from langocc.rendering.sampling import grid_padding, grid_sample_coords, lookup_support, plan_samples

__all__ = ["render_rays_reference", "weights_from_density", "check_render_inputs", "common_float"]


def check_render_inputs(density: torch.Tensor, features: torch.Tensor, origins: torch.Tensor,
                        directions: torch.Tensor, grid: GridConfig) -> None:
    """Shape contract of the renderers (ValueError naming the actual shapes)."""
    if density.ndim != 3 or tuple(density.shape) != tuple(grid.shape):
        raise ValueError(f"density must be [X,Y,Z]={tuple(grid.shape)}, got {tuple(density.shape)}")
    if features.ndim != 4 or tuple(features.shape[1:]) != tuple(grid.shape):
        raise ValueError(f"features must be [C,X,Y,Z] with XYZ={tuple(grid.shape)}, got {tuple(features.shape)}")
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"origins/directions must be [R,3], got {tuple(origins.shape)}, {tuple(directions.shape)}")


def common_float(density: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Render in one dtype: the promoted dtype of both volumes, at least float32 (bf16/fp16 volumes from autocast
    are rendered in float32; the cast is differentiable)."""
    dtype = torch.promote_types(density.dtype, features.dtype)
    if dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    return density.to(dtype), features.to(dtype)


def weights_from_density(sigma: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rendering weights along each ray.

    .. math:: w_i = T_i (1 - e^{-\\sigma_i \\delta_i}),\\quad T_i = \\exp(-\\sum_{j<i} \\sigma_j \\delta_j)

    Args: sigma, delta: (R, S). Returns (weights (R, S), transmittance T_i (R, S), exclusive of sample i).
    Differentiable in ``sigma``.
    """
    tau = sigma * delta
    tau_before = torch.cumsum(tau, dim=-1) - tau  # exclusive prefix sum
    transmittance = torch.exp(-tau_before)
    weights = transmittance * (1.0 - torch.exp(-tau))
    return weights, transmittance


def render_rays_reference(
    density: torch.Tensor,
    features: torch.Tensor,
    origins: torch.Tensor,
    directions: torch.Tensor,
    grid: GridConfig,
    near: float,
    far: float,
    n_samples: int,
    stratified: bool = False,
    generator: Optional[torch.Generator] = None,
    density_scale: float = 1.0,
    importance_samples: int = 0,
    sampler: str = "uniform",
) -> RenderResult:
    """Volume-render voxel features along rays (dense reference).

    ``sigma_i = density_scale * density(r(t_i))`` (the sigmoid density used directly as in the authors' code, scale 1),
    0 where the lookup does not reach (:func:`.sampling.lookup_support`); ``psi_i = features(r(t_i))``; both trilinear (see :mod:`.sampling`).
    Rendered feature ``sum_i w_i psi_i``, depth ``sum_i w_i t_i``, opacity ``sum_i w_i``.

    Args:
        density: [X, Y, Z] in [0, 1]. features: [C, X, Y, Z]. origins, directions: [R, 3] in the grid frame
        (directions unit). near, far, n_samples, stratified, generator, importance_samples, sampler:
        see :func:`.sampling.plan_samples` (S samples per ray: n_samples, n_samples + importance_samples, or
        importance_samples with the proposal sampler).
    Returns: :class:`RenderResult` (features [R, C], depth [R], opacity [R], weights [R, S], t [R, S]).
    Gradients flow to ``density`` and ``features`` (not to the rays).
    """
    check_render_inputs(density, features, origins, directions, grid)
    density, features = common_float(density, features)
    R = origins.shape[0]
    t, delta = plan_samples(density, origins, directions, grid, near, far, n_samples, stratified, generator,
                            importance_samples, density_scale, sampler)
    S = t.shape[1]
    points = origins[:, None, :].to(t.dtype) + t[..., None] * directions[:, None, :].to(t.dtype)  # (R, S, 3)
    inside = lookup_support(points, grid)  # (R, S)
    g = grid_sample_coords(points, grid)[None, :, :, None, :]  # (1, R, S, 1, 3)
    pad = grid_padding(grid)
    dens = F.grid_sample(density[None, None], g, mode="bilinear", padding_mode=pad, align_corners=True)
    sigma = density_scale * dens[0, 0, :, :, 0] * inside.to(t.dtype)  # (R, S)
    weights, _ = weights_from_density(sigma, delta)
    psi = F.grid_sample(features[None], g, mode="bilinear", padding_mode=pad, align_corners=True)
    psi = psi[0, :, :, :, 0]  # (C, R, S)
    rendered = torch.einsum("rs,crs->rc", weights, psi)
    return RenderResult(
        features=rendered,
        depth=(weights * t).sum(dim=-1),
        opacity=weights.sum(dim=-1),
        weights=weights,
        t=t,
        n_feature_samples=R * S,
    )
