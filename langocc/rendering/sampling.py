"""Sample positions along rays and the voxel-grid lookup shared by both renderers.

Sampling (stratified as in NeRF / nerfacc's uniform marching): the interval [near, far] is cut into
``n_samples`` equal bins ``[e_i, e_{i+1}]`` with ``e_i = near + i (far - near) / n_samples``. Sample i sits at the
bin centre (``stratified=False``) or uniformly jittered inside its bin (``stratified=True``); its length is the bin
width, ``delta_i = (far - near) / n_samples``, so ``sum_i delta_i = far - near`` for any jitter.

Grid lookup: voxel (i, j, k) of a grid with bounds ``[x_min, y_min, z_min, x_max, y_max, z_max]`` and
shape (X, Y, Z) has its centre at ``min + (idx + 0.5) * voxel_size`` (docs/design.md). A point p has continuous
voxel coordinates ``u = (p - min) / voxel_size - 0.5`` (voxel centres at integers). Trilinear interpolation uses
the 8 voxel centres around u; between the outermost voxel centres and the grid boundary the value of the
outermost voxel is used (clamping = ``F.grid_sample(..., align_corners=True, padding_mode="border")`` with
``g = 2 u / (S - 1) - 1``), and points outside the bounds get density 0.
"""
from __future__ import annotations

from typing import Optional

import torch

from langocc.config import GridConfig

__all__ = ["sample_along_rays", "points_to_voxel_coords", "inside_grid", "trilinear_corners", "grid_sample_coords"]


def sample_along_rays(
    n_rays: int,
    near: float,
    far: float,
    n_samples: int,
    stratified: bool,
    generator: Optional[torch.Generator] = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances ``t`` (n_rays, n_samples) and lengths ``delta`` (n_rays, n_samples) of the samples.

    ``t_i = near + (i + u_i) (far - near) / n_samples`` with ``u_i ~ U[0, 1)`` per ray and sample when stratified,
    ``u_i = 0.5`` otherwise; ``delta_i = (far - near) / n_samples``. The random numbers come from ``generator``
    (drawn on its device), so two calls with equally seeded generators give the same samples.
    """
    if not far > near:
        raise ValueError(f"far ({far}) must be larger than near ({near})")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    step = (far - near) / n_samples
    base = near + step * torch.arange(n_samples, device=device, dtype=dtype)
    if stratified:
        gen_device = generator.device if generator is not None else device
        u = torch.rand((n_rays, n_samples), generator=generator, device=gen_device, dtype=dtype).to(device)
    else:
        u = torch.full((n_rays, n_samples), 0.5, device=device, dtype=dtype)
    t = base + step * u
    delta = torch.full_like(t, step)
    return t, delta


def _grid_tensors(grid: GridConfig, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    lo = torch.tensor(grid.bounds[:3], dtype=like.dtype, device=like.device)
    hi = torch.tensor(grid.bounds[3:], dtype=like.dtype, device=like.device)
    vs = torch.tensor(grid.voxel_size, dtype=like.dtype, device=like.device)
    return lo, hi, vs


def points_to_voxel_coords(points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Continuous voxel coordinates ``u = (p - min) / voxel_size - 0.5`` of points (..., 3) (centres at integers)."""
    lo, _, vs = _grid_tensors(grid, points)
    return (points - lo) / vs - 0.5


def inside_grid(points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Bool (...,): ``min <= p <= max`` on all three axes."""
    lo, hi, _ = _grid_tensors(grid, points)
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def grid_sample_coords(points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Normalised ``F.grid_sample`` coordinates (..., 3) for a volume stored as [C, X, Y, Z] (= [C, D, H, W]).

    ``g_a = 2 u_a / (S_a - 1) - 1`` per axis with ``align_corners=True`` (0 on an axis with a single voxel);
    the last dimension is ordered (z, y, x) = (W, H, D) as grid_sample expects.
    """
    u = points_to_voxel_coords(points, grid)
    sizes = torch.tensor(grid.shape, dtype=points.dtype, device=points.device)
    denom = torch.clamp(sizes - 1, min=1)
    g = torch.where(sizes > 1, 2 * u / denom - 1, torch.zeros_like(u))
    return g.flip(-1)


def trilinear_corners(points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 voxels around each point and their trilinear weights (clamped at the border).

    Args:
        points: (P, 3) in the grid frame (callers pass points inside the bounds).
    Returns:
        flat_index (P, 8) int64 into a [X*Y*Z] flattening (index = (i Y + j) Z + k) and weights (P, 8)
        summing to 1; ``value(p) = sum_c weights[p, c] * volume_flat[flat_index[p, c]]``.
    """
    X, Y, Z = grid.shape
    sizes = torch.tensor(grid.shape, device=points.device)
    u = points_to_voxel_coords(points, grid)
    u = torch.minimum(torch.clamp(u, min=0.0), (sizes - 1).to(u.dtype))
    i0 = torch.minimum(torch.floor(u).long(), torch.clamp(sizes - 2, min=0))
    frac = u - i0.to(u.dtype)  # in [0, 1]; 0 on single-voxel axes
    i1 = torch.minimum(i0 + 1, sizes - 1)
    idx, wts = [], []
    for cx in (0, 1):
        ix = i1[:, 0] if cx else i0[:, 0]
        wx = frac[:, 0] if cx else 1 - frac[:, 0]
        for cy in (0, 1):
            iy = i1[:, 1] if cy else i0[:, 1]
            wy = frac[:, 1] if cy else 1 - frac[:, 1]
            for cz in (0, 1):
                iz = i1[:, 2] if cz else i0[:, 2]
                wz = frac[:, 2] if cz else 1 - frac[:, 2]
                idx.append((ix * Y + iy) * Z + iz)
                wts.append(wx * wy * wz)
    return torch.stack(idx, dim=1), torch.stack(wts, dim=1)


@torch.no_grad()
def density_at(density: torch.Tensor, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Trilinear density (...,) at points (..., 3), 0 outside the grid bounds (no gradient; used for planning)."""
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    inside = inside_grid(flat, grid)
    out = torch.zeros(flat.shape[0], dtype=density.dtype, device=density.device)
    if inside.any():
        idx, w = trilinear_corners(flat[inside], grid)
        out[inside] = (density.reshape(-1)[idx] * w.to(density.dtype)).sum(dim=1)
    return out.view(shape)


@torch.no_grad()
def importance_resample(t: torch.Tensor, weights: torch.Tensor, near: float, far: float, n_fine: int,
                        stratified: bool, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """``n_fine`` distances per ray drawn from the piecewise-constant PDF of the coarse ``weights`` (R, S) over the
    coarse bins ``[near + i step, near + (i + 1) step]`` (inverse-CDF sampling, NeRF's hierarchical sampling).

    ``u`` is stratified-uniform (``(j + U[0,1)) / n_fine``) in training and ``(j + 0.5) / n_fine`` otherwise. A
    small constant (1e-5 per bin) keeps rays without weight sampled uniformly. Returns (R, n_fine), unsorted.
    """
    R, S = weights.shape
    step = (far - near) / S
    edges = near + step * torch.arange(S + 1, device=t.device, dtype=t.dtype)
    pdf = weights + 1e-5
    pdf = pdf / pdf.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)  # (R, S + 1)
    cdf[:, -1] = 1.0
    base = torch.arange(n_fine, device=t.device, dtype=t.dtype)
    if stratified:
        gen_device = generator.device if generator is not None else t.device
        jitter = torch.rand((R, n_fine), generator=generator, device=gen_device, dtype=t.dtype).to(t.device)
    else:
        jitter = torch.full((R, n_fine), 0.5, device=t.device, dtype=t.dtype)
    u = (base + jitter) / n_fine
    hi = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, S)
    lo = hi - 1
    c_lo, c_hi = cdf.gather(1, lo), cdf.gather(1, hi)
    frac = (u - c_lo) / torch.clamp(c_hi - c_lo, min=1e-12)
    return edges[lo] + frac.clamp(0, 1) * step


def intervals_from_sorted(t_sorted: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """Lengths of the intervals that tile [near, far] around sorted samples: boundaries at ``near``, the midpoints
    between neighbours, and ``far`` (so ``sum delta = far - near``)."""
    mids = 0.5 * (t_sorted[:, 1:] + t_sorted[:, :-1])
    lo = torch.cat([torch.full_like(t_sorted[:, :1], near), mids], dim=1)
    hi = torch.cat([mids, torch.full_like(t_sorted[:, :1], far)], dim=1)
    return hi - lo


def plan_samples(density: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, grid: GridConfig,
                 near: float, far: float, n_samples: int, stratified: bool,
                 generator: Optional[torch.Generator] = None, importance_samples: int = 0,
                 density_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The sample distances ``t`` and lengths ``delta`` (R, S') both renderers use (S' = n_samples + importance).

    Without importance sampling: :func:`sample_along_rays`. With it (the authors' code: 50 uniform + 100 importance
    samples): the uniform samples' weights (density looked up without gradient) give a PDF, ``importance_samples``
    more distances are drawn from it (:func:`importance_resample`), all distances are sorted and each sample gets
    the interval between the midpoints to its neighbours (:func:`intervals_from_sorted`). Rendering then uses all
    S' samples with their ``delta``; gradients do not flow through the sample positions.
    """
    R = origins.shape[0]
    t, delta = sample_along_rays(R, near, far, n_samples, stratified, generator, origins.device, density.dtype)
    if importance_samples <= 0:
        return t, delta
    with torch.no_grad():
        pts = origins[:, None, :].to(t.dtype) + t[..., None] * directions[:, None, :].to(t.dtype)
        sigma = density_scale * density_at(density.detach(), pts, grid)
        tau = sigma * delta
        w = torch.exp(-(torch.cumsum(tau, -1) - tau)) * (1 - torch.exp(-tau))
        t_fine = importance_resample(t, w, near, far, importance_samples, stratified, generator)
        t_all = torch.sort(torch.cat([t, t_fine], dim=1), dim=1).values
        return t_all, intervals_from_sorted(t_all, near, far)
