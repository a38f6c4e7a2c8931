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
