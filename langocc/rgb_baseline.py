"""The RGB-rendering baseline (``model.rgb_head``): the colours of the rays from the spherical-harmonics colour head.

The head gives 3 K coefficients per voxel (K = (``model.sh_degree`` + 1)^2, colour-major: ``psi[c K + k]``).
``model.rgb_render`` says how a ray's colour is formed from them:

* ``authors`` (their ``SH_RGBRenderModule``): a sigmoid per voxel, ``c = sigmoid(psi)`` in (0, 1)^{3K}; at each
  sample i of a ray with unit direction d the coefficients are read with the grid lookup (``grid.lookup``) and the
  sample's colour is ``rgb_i = clip(sum_k c_k(p_i) Y'_k(d), 0, 1)`` per channel; the ray's colour is
  ``sum_i w_i rgb_i`` (the rendering weights, no background). ``Y'`` is the real SH basis without the
  Condon-Shortley phase (nerfstudio's ``components_from_spherical_harmonics``, which the authors call): the basis
  of :func:`langocc.model.heads.sh_basis` with every odd-m function negated. Their ``sh_deg = 3`` is 3 levels,
  K = 9, i.e. ``model.sh_degree: 2``.
* ``ray_sigmoid``: the raw coefficients are rendered like any feature (``F = sum_i w_i psi_i``) and the colour is
  ``sigmoid(sum_k F_k Y_k(d))`` once per ray (:func:`langocc.model.heads.sh_to_rgb`).

The loss (``loss.name``) is ``rgb_l1`` (the authors') or ``rgb_mse`` (:mod:`langocc.losses`).
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import torch
import torch.nn.functional as F

from langocc.config import GridConfig, ModelConfig
from langocc.model.heads import sh_basis, sh_n_coeffs, sh_to_rgb
from langocc.rendering.result import RenderResult
from langocc.rendering.sampling import grid_padding, grid_sample_coords

__all__ = ["RGB_RENDERS", "sh_basis_without_phase", "sample_colours", "ray_colours"]

RGB_RENDERS = ("authors", "ray_sigmoid")


def _odd_m_signs(degree: int, like: torch.Tensor) -> torch.Tensor:
    """(K,): -1 for the basis functions of odd order m (index ``k = l^2 + l + m``), else 1."""
    signs = []
    for k in range(sh_n_coeffs(degree)):
        l_ = math.isqrt(k)
        signs.append(-1.0 if (k - l_ * l_ - l_) % 2 else 1.0)
    return torch.tensor(signs, dtype=like.dtype, device=like.device)


def sh_basis_without_phase(directions: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis [R, K] of unit ``directions`` [R, 3] without the Condon-Shortley phase (the authors' /
    nerfstudio's signs: ``Y'_1 = 0.4886 y``, ``Y'_3 = 0.4886 x``, ``Y'_5 = 1.0925 y z``, ...)."""
    basis = sh_basis(directions, degree)
    return basis * _odd_m_signs(degree, basis)


def sample_colours(coefficients: torch.Tensor, weights: torch.Tensor, t: torch.Tensor, origins: torch.Tensor,
                   directions: torch.Tensor, grid: GridConfig, degree: int) -> torch.Tensor:
    """The authors' ray colours [R, 3]: ``sum_i w_i clip(sum_k c_k(p_i) Y'_k(d), 0, 1)``.

    Args:
        coefficients: [3 K, X, Y, Z] per-voxel SH coefficients (after the sigmoid), colour-major.
        weights, t: [R, S] rendering weights and distances of the rendered samples (a :class:`RenderResult`'s).
        origins, directions: [R, 3] the rays (unit directions), in the grid frame.
    Differentiable in ``coefficients`` and ``weights``.
    """
    k = sh_n_coeffs(degree)
    if coefficients.ndim != 4 or coefficients.shape[0] != 3 * k:
        raise ValueError(f"expected coefficients [{3 * k}, X, Y, Z] for degree {degree}, got "
                         f"{tuple(coefficients.shape)}")
    R, S = weights.shape
    dtype = coefficients.dtype
    points = origins[:, None, :].to(dtype) + t[..., None].to(dtype) * directions[:, None, :].to(dtype)  # (R, S, 3)
    g = grid_sample_coords(points, grid)[None, :, :, None, :]  # (1, R, S, 1, 3)
    c = F.grid_sample(coefficients[None], g, mode="bilinear", padding_mode=grid_padding(grid), align_corners=True)
    c = c[0, :, :, :, 0].reshape(3, k, R, S)
    basis = sh_basis_without_phase(directions.to(dtype), degree)  # (R, K)
    rgb = torch.einsum("ckrs,rk->crs", c, basis).clamp(0.0, 1.0)  # (3, R, S)
    return torch.einsum("crs,rs->rc", rgb, weights.to(dtype))


def ray_colours(outputs, results: Sequence[RenderResult], origins: Sequence[torch.Tensor],
                directions: Sequence[torch.Tensor], model: ModelConfig, grid: GridConfig) -> list[RenderResult]:
    """``results`` (the renders of each sample's rays, :func:`langocc.rendering.render_outputs`) with their
    features replaced by the rays' colours [R_b, 3] as ``model.rgb_render`` forms them (module docstring);
    ``outputs`` is the network's :class:`~langocc.model.VoxelOutputs` (``authors`` reads its feature volume, so
    the results need their ``weights`` and ``t``)."""
    if model.rgb_render not in RGB_RENDERS:
        raise ValueError(f"model.rgb_render must be one of {', '.join(RGB_RENDERS)}, got {model.rgb_render!r}")
    if model.rgb_render == "ray_sigmoid":
        return [replace(rr, features=sh_to_rgb(rr.features, d, model.sh_degree)) for rr, d in zip(results, directions)]
    coefficients = torch.sigmoid(outputs.features.float())  # (B, 3K, X, Y, Z)
    out = []
    for b, rr in enumerate(results):
        if rr.weights is None or rr.t is None:
            raise ValueError("rgb_render=authors needs the rendering weights and sample distances of each ray")
        out.append(replace(rr, features=sample_colours(coefficients[b], rr.weights, rr.t, origins[b], directions[b],
                                                       grid, model.sh_degree)))
    return out
