"""Sample positions along rays and the voxel-grid lookup shared by both renderers.

Sampling (``render.sampler``):

* ``uniform`` (stratified as in NeRF / nerfacc's uniform marching): the interval [near, far] is cut into
  ``n_samples`` equal bins ``[e_i, e_{i+1}]`` with ``e_i = near + i (far - near) / n_samples``. Sample i sits at the
  bin centre (``stratified=False``) or uniformly jittered inside its bin (``stratified=True``); its length is the
  bin width, ``delta_i = (far - near) / n_samples``. ``importance_samples`` > 0 adds that many points drawn from the
  uniform samples' weights, and all of them are rendered (:func:`plan_samples`).
* ``proposal`` (the authors' code: nerfacc's ``PropNetEstimator`` with the density grid as its proposal):
  ``n_samples`` intervals with jittered edges, then ``importance_samples`` intervals drawn from their weights
  (:func:`proposal_intervals`); only the second set is rendered.

Grid lookup (``grid.lookup``): continuous voxel coordinates ``u`` of a point p, trilinear interpolation between
the 8 voxels around it (``F.grid_sample(..., align_corners=True)`` with ``g = 2 u / (S - 1) - 1``).

* ``centres``: voxel (i, j, k) of a grid with bounds ``[x_min, y_min, z_min, x_max, y_max, z_max]`` and shape
  (X, Y, Z) has its centre at ``min + (idx + 0.5) * voxel_size`` (docs/design.md, the Occ3D convention), so
  ``u = (p - min) / voxel_size - 0.5``. Between the outermost voxel centres and the bounds the value of the
  outermost voxel is used (``padding_mode="border"``) and points outside the bounds get density 0.
* ``bounds`` (the authors' code): ``g = 2 (p - min) / (max - min) - 1``, i.e. ``u = (p - min) / (max - min)
  (S - 1)``: voxel 0 sits on ``min`` and voxel S - 1 on ``max`` (z: -1.0 m instead of the Occ3D centre -0.8 m),
  with zero padding (``padding_mode="zeros"``: a voxel outside the volume counts as 0, so values fade to 0 within
  one voxel spacing outside the bounds).
"""
from __future__ import annotations

from typing import Optional

import torch

from langocc.config import GridConfig

__all__ = ["sample_along_rays", "points_to_voxel_coords", "inside_grid", "lookup_support", "grid_padding",
           "trilinear_corners", "grid_sample_coords", "proposal_intervals", "plan_samples", "SAMPLERS", "LOOKUPS"]

SAMPLERS = ("uniform", "proposal")
LOOKUPS = ("centres", "bounds")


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
    """Continuous voxel coordinates (..., 3) of points (voxel centres at integers): ``u = (p - min) / voxel_size -
    0.5`` (``grid.lookup: centres``) or ``u = (p - min) / (max - min) (S - 1)`` (``bounds``)."""
    lo, hi, vs = _grid_tensors(grid, points)
    if _lookup(grid) == "bounds":
        sizes = torch.tensor(grid.shape, dtype=points.dtype, device=points.device)
        return (points - lo) / (hi - lo) * (sizes - 1)
    return (points - lo) / vs - 0.5


def _lookup(grid: GridConfig) -> str:
    mode = getattr(grid, "lookup", "centres")
    if mode not in LOOKUPS:
        raise ValueError(f"grid.lookup must be one of {LOOKUPS}, got {mode!r}")
    return mode


def inside_grid(points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Bool (...,): ``min <= p <= max`` on all three axes."""
    lo, hi, _ = _grid_tensors(grid, points)
    return ((points >= lo) & (points <= hi)).all(dim=-1)


def lookup_support(points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Bool (...,): where the grid lookup can be non-zero. ``centres``: inside the bounds (:func:`inside_grid`;
    density is 0 outside). ``bounds``: ``-1 < u < S`` on every axis (zero padding reaches one voxel spacing
    beyond the outer voxels)."""
    if _lookup(grid) == "centres":
        return inside_grid(points, grid)
    u = points_to_voxel_coords(points, grid)
    sizes = torch.tensor(grid.shape, dtype=u.dtype, device=u.device)
    return ((u > -1) & (u < sizes)).all(dim=-1)


def grid_padding(grid: GridConfig) -> str:
    """``F.grid_sample`` padding mode of the lookup: ``border`` (``centres``) or ``zeros`` (``bounds``)."""
    return "zeros" if _lookup(grid) == "bounds" else "border"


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
    """The 8 voxels around each point and their trilinear weights.

    Args:
        points: (P, 3) in the grid frame (callers pass points of :func:`lookup_support`).
    Returns:
        flat_index (P, 8) int64 into a [X*Y*Z] flattening (index = (i Y + j) Z + k) and weights (P, 8);
        ``value(p) = sum_c weights[p, c] * volume_flat[flat_index[p, c]]``. ``centres``: coordinates clamped to the
        outer voxel centres (border padding), weights sum to 1. ``bounds``: a corner outside the grid gets weight 0
        (zero padding; its index is clamped to a valid voxel).
    """
    X, Y, Z = grid.shape
    sizes = torch.tensor(grid.shape, device=points.device)
    u = points_to_voxel_coords(points, grid)
    zeros = _lookup(grid) == "bounds"
    if zeros:
        i0 = torch.floor(u).long()
    else:
        u = torch.minimum(torch.clamp(u, min=0.0), (sizes - 1).to(u.dtype))
        i0 = torch.minimum(torch.floor(u).long(), torch.clamp(sizes - 2, min=0))
    frac = u - i0.to(u.dtype)  # in [0, 1]; 0 on single-voxel axes
    i1 = i0 + 1
    valid0 = (i0 >= 0) & (i0 <= sizes - 1)
    valid1 = (i1 >= 0) & (i1 <= sizes - 1)
    i0 = torch.minimum(torch.clamp(i0, min=0), sizes - 1)
    i1 = torch.minimum(torch.clamp(i1, min=0), sizes - 1)
    if zeros:
        w0, w1 = (1 - frac) * valid0.to(frac.dtype), frac * valid1.to(frac.dtype)
    else:
        w0, w1 = 1 - frac, frac
    idx, wts = [], []
    for cx in (0, 1):
        ix, wx = (i1[:, 0], w1[:, 0]) if cx else (i0[:, 0], w0[:, 0])
        for cy in (0, 1):
            iy, wy = (i1[:, 1], w1[:, 1]) if cy else (i0[:, 1], w0[:, 1])
            for cz in (0, 1):
                iz, wz = (i1[:, 2], w1[:, 2]) if cz else (i0[:, 2], w0[:, 2])
                idx.append((ix * Y + iy) * Z + iz)
                wts.append(wx * wy * wz)
    return torch.stack(idx, dim=1), torch.stack(wts, dim=1)


@torch.no_grad()
def density_at(density: torch.Tensor, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Trilinear density (...,) at points (..., 3), 0 outside :func:`lookup_support` (no gradient; used for
    planning)."""
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    inside = lookup_support(flat, grid)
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


def proposal_intervals(edges: torch.Tensor, cdf: torch.Tensor, n: int, stratified: bool,
                       generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """``n`` intervals per ray (their n + 1 edges, (R, n + 1)) drawn from a piecewise-linear CDF: nerfacc's
    ``importance_sampling`` as its ``PropNetEstimator`` calls it.

    ``edges`` (R, E) ascending and ``cdf`` (R, E) non-decreasing at those edges. Per ray, with one jitter
    ``b ~ U[0, 1)`` shared by the ray's samples (``b = 1/2`` when not stratified) and
    ``u_j = c_0 + (j + b) (c_{E-1} - c_0) / n`` (j = 0..n-1), sample ``s_j`` is the inverse CDF at ``u_j``
    (linear inside the edge interval ``c_{p-1} <= u_j < c_p``; the interval's midpoint where it carries no mass).
    The interval edges are the midpoints between neighbouring samples, the first ``max(s_0 - (s_1 - s_0) / 2,
    e_0)`` and the last ``min(s_{n-1} + (s_{n-1} - s_{n-2}) / 2, e_{E-1})``. With a uniform CDF over [near, far]
    this gives n equal intervals whose edges are all shifted by one jitter (clipped at near and far).
    """
    R, E = edges.shape
    if n < 2:
        raise ValueError(f"proposal sampling needs at least 2 intervals per ray, got {n}")
    if stratified:
        gen_device = generator.device if generator is not None else edges.device
        b = torch.rand((R, 1), generator=generator, device=gen_device, dtype=edges.dtype).to(edges.device)
    else:
        b = torch.full((R, 1), 0.5, device=edges.device, dtype=edges.dtype)
    c0, c1 = cdf[:, :1], cdf[:, -1:]
    j = torch.arange(n, device=edges.device, dtype=edges.dtype)
    u = c0 + (j + b) * (c1 - c0) / n  # (R, n)
    p = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True)
    p0, p1 = (p - 1).clamp(0, E - 1), p.clamp(0, E - 1)
    u_lo, u_hi = cdf.gather(1, p0), cdf.gather(1, p1)
    t_lo, t_hi = edges.gather(1, p0), edges.gather(1, p1)
    flat = (u_hi - u_lo) < 1e-10
    s = torch.where(flat, 0.5 * (t_lo + t_hi), t_lo + (u - u_lo) * (t_hi - t_lo) / torch.where(flat, 1.0, u_hi - u_lo))
    mids = 0.5 * (s[:, 1:] + s[:, :-1])
    first = torch.maximum(s[:, :1] - 0.5 * (s[:, 1:2] - s[:, :1]), edges[:, :1])
    last = torch.minimum(s[:, -1:] + 0.5 * (s[:, -1:] - s[:, -2:-1]), edges[:, -1:])
    return torch.cat([first, mids, last], dim=1)


def _proposal_samples(density: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, grid: GridConfig,
                      near: float, far: float, n_coarse: int, n_fine: int, stratified: bool,
                      generator: Optional[torch.Generator], density_scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    R = origins.shape[0]
    dtype = density.dtype
    edges = torch.tensor([near, far], dtype=dtype, device=origins.device).expand(R, 2)
    cdf = torch.tensor([0.0, 1.0], dtype=dtype, device=origins.device).expand(R, 2)
    coarse = proposal_intervals(edges, cdf, n_coarse, stratified, generator)  # (R, n_coarse + 1)
    t, delta = 0.5 * (coarse[:, 1:] + coarse[:, :-1]), coarse[:, 1:] - coarse[:, :-1]
    pts = origins[:, None, :].to(dtype) + t[..., None] * directions[:, None, :].to(dtype)
    tau = density_scale * density_at(density.detach(), pts, grid) * delta
    trans = torch.exp(-(torch.cumsum(tau, -1) - tau))  # T_i before each coarse interval
    cdf = 1.0 - torch.cat([trans, torch.zeros_like(trans[:, :1])], dim=1)  # (R, n_coarse + 1), ends at 1
    fine = proposal_intervals(coarse, cdf, n_fine, stratified, generator)
    return 0.5 * (fine[:, 1:] + fine[:, :-1]), fine[:, 1:] - fine[:, :-1]


def plan_samples(density: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, grid: GridConfig,
                 near: float, far: float, n_samples: int, stratified: bool,
                 generator: Optional[torch.Generator] = None, importance_samples: int = 0,
                 density_scale: float = 1.0, sampler: str = "uniform") -> tuple[torch.Tensor, torch.Tensor]:
    """The sample distances ``t`` and lengths ``delta`` (R, S') both renderers use.

    ``sampler="uniform"`` without importance samples: :func:`sample_along_rays` (S' = n_samples). With
    ``importance_samples`` > 0: the uniform samples' weights (density looked up without gradient) give a PDF,
    ``importance_samples`` more distances are drawn from it (:func:`importance_resample`), all distances are sorted
    and each sample gets the interval between the midpoints to its neighbours (:func:`intervals_from_sorted`);
    S' = n_samples + importance_samples are rendered.

    ``sampler="proposal"`` (the authors' code: 50 + 100): ``n_samples`` coarse intervals with jittered edges over
    [near, far] (:func:`proposal_intervals` on a uniform CDF); their transmittance ``T_i`` (density without
    gradient) gives the CDF ``1 - [T_0 .. T_{n-1}, 0]`` at the coarse edges (the mass the coarse samples leave
    over lands in the last interval); ``importance_samples`` fine intervals are drawn from it and only they are
    rendered, at their midpoints with their widths (S' = importance_samples). Gradients never flow through the
    sample positions.
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"render.sampler must be one of {SAMPLERS}, got {sampler!r}")
    if sampler == "proposal":
        if importance_samples < 2 or n_samples < 2:
            raise ValueError(f"the proposal sampler needs n_samples >= 2 and importance_samples >= 2, got "
                             f"{n_samples} and {importance_samples}")
        with torch.no_grad():
            return _proposal_samples(density, origins, directions, grid, near, far, n_samples, importance_samples,
                                     stratified, generator, density_scale)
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
