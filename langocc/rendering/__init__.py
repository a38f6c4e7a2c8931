"""Rays and differentiable volume rendering of voxel density + features.

* :func:`rays_from_pixels` - camera rays in the reference frame ego(t0) (``rays.py``).
* :func:`render_rays` - fast path used in training (``fast.py``); :func:`render_rays_reference` - dense
  reference (``reference.py``); both return a :class:`RenderResult`.
* :func:`render_rays_batched` - either renderer over a batch of volumes.
* :func:`render_outputs` - the network's outputs (:class:`langocc.model.VoxelOutputs`) at per-sample rays, as the
  trainer renders them (fast: from the factored feature volume, never forming the dense one).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional, Sequence

import torch

from langocc.config import GridConfig, RenderConfig
from langocc.rendering.fast import render_rays
from langocc.rendering.rays import camera_to_reference, rays_from_cameras, rays_from_pixels
from langocc.rendering.reference import render_rays_reference, weights_from_density
from langocc.rendering.result import RenderResult

__all__ = [
    "RenderResult",
    "render_rays",
    "render_rays_reference",
    "render_rays_batched",
    "render_with_config",
    "render_outputs",
    "rays_from_pixels",
    "rays_from_cameras",
    "camera_to_reference",
    "weights_from_density",
]


def render_with_config(density, features, origins, directions, grid: GridConfig, render: RenderConfig,
                       training: bool = True, generator: Optional[torch.Generator] = None) -> RenderResult:
    """Render one volume with the settings of a :class:`RenderConfig` (fast or reference; jitter only in training)."""
    kwargs = dict(near=render.near, far=render.far, n_samples=render.n_samples,
                  stratified=bool(render.stratified and training), generator=generator,
                  density_scale=render.density_scale, importance_samples=render.importance_samples,
                  sampler=render.sampler)
    if render.fast:
        return render_rays(density, features, origins, directions, grid, early_stop_eps=render.early_stop_eps, **kwargs)
    return render_rays_reference(density, features, origins, directions, grid, **kwargs)


def render_rays_batched(density: torch.Tensor, features: torch.Tensor, origins: Sequence[torch.Tensor],
                        directions: Sequence[torch.Tensor], grid: GridConfig, render: RenderConfig,
                        training: bool = True, generator: Optional[torch.Generator] = None) -> list[RenderResult]:
    """Render ``density`` [B, X, Y, Z] / ``features`` [B, C, X, Y, Z] at per-sample rays ``origins[b]``,
    ``directions[b]`` ([R_b, 3] each; R_b may differ). Returns one :class:`RenderResult` per batch element."""
    if density.ndim != 4 or features.ndim != 5 or len(origins) != density.shape[0] or len(directions) != density.shape[0]:
        raise ValueError(f"expected density [B,X,Y,Z], features [B,C,X,Y,Z] and B ray sets, got "
                         f"{tuple(density.shape)}, {tuple(features.shape)}, {len(origins)}, {len(directions)}")
    return [render_with_config(density[b], features[b], origins[b], directions[b], grid, render, training, generator)
            for b in range(density.shape[0])]


def render_outputs(outputs, origins: Sequence[torch.Tensor], directions: Sequence[torch.Tensor], grid: GridConfig,
                   render: RenderConfig, training: bool = True,
                   generator: Optional[torch.Generator] = None) -> list[RenderResult]:
    """Render network outputs (a :class:`langocc.model.VoxelOutputs`: density [B, X, Y, Z] and a feature volume) at
    per-sample rays; one :class:`RenderResult` (features [R_b, L]) per batch element. What the trainer calls.

    ``render.fast`` and factored outputs (``outputs.basis`` [B, K+1, X, Y, Z], ``outputs.project``, as
    :class:`~langocc.model.LangOccNet` returns them): the fast renderer renders the K + 1 basis channels and each
    ray's result is projected to L, ``F_r = [W | b] sum_i w_i basis(p_i) = sum_i w_i psi(p_i)`` (the output layer is
    affine and the trilinear weights sum to 1), so the dense L-channel volume and its gradient are never formed.
    Otherwise (``render.fast: false``, the dense reference, or a dense ``features``): ``outputs.features`` (the head
    evaluated at every voxel) rendered by :func:`render_rays_batched`.
    """
    density = outputs.density.float()
    if render.fast and getattr(outputs, "factored", False):
        results = render_rays_batched(density, outputs.basis.float(), origins, directions, grid, render, training,
                                      generator)
        return [replace(r, features=outputs.project(r.features)) for r in results]
    return render_rays_batched(density, outputs.features.float(), origins, directions, grid, render, training,
                               generator)
