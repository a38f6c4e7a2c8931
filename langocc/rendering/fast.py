"""Fast volume renderer: the same function as :func:`render_rays_reference`, with far less work.

How it differs (and why the result is the same):

1. Samples outside the grid bounds have density exactly 0 (so weight exactly 0); they are dropped before any
   lookup.
2. The density (1 channel) is looked up at the remaining samples and the weights ``w_i`` are computed densely
   per ray, exactly as in the reference (cheap: R x S scalars), so the rendered depth and opacity are identical.
3. Features (C channels, the expensive part) are looked up only at samples whose transmittance ``T_i`` is still
   above ``early_stop_eps`` (early ray termination). The dropped samples have ``w_i < T_i <= eps`` and carry
   at most ``(T_final_at_stop) * max|psi|`` of the rendered feature, so values and gradients differ from the
   reference by at most ``eps * max|psi|`` (default eps 1e-5; ``early_stop_eps=0`` gives the exact reference).
4. Feature lookup, weighting and the sum along each ray are fused into one sparse matrix product:
   ``F_r = sum_{i in r} sum_c (w_i b_ic) V[idx_ic]`` with trilinear corner weights ``b_ic`` and the rows
   ``V[idx]`` of the channels-last volume [X*Y*Z, C], i.e. ``F = A V`` with a sparse (R x X*Y*Z) matrix A whose
   entries are the coefficients ``w_i b_ic`` (duplicates summed). :class:`WeightedVoxelSum` never materialises
   the (R, S, C) sample features; its backward is ``A^T grad_F`` for the voxels and a sampled dense-dense
   product for the coefficients (which carries the gradient on to the weights and the density).
"""
from __future__ import annotations

import warnings
from typing import Optional

import torch

from langocc.config import GridConfig
from langocc.rendering.reference import check_render_inputs, common_float, weights_from_density
from langocc.rendering.result import RenderResult
from langocc.rendering.sampling import lookup_support, plan_samples, trilinear_corners

__all__ = ["render_rays", "WeightedVoxelSum", "weighted_voxel_sum"]

def _coalesced_csr(coef: torch.Tensor, row: torch.Tensor, col: torch.Tensor, n_rows: int, n_cols: int):
    """CSR matrix A (n_rows x n_cols) with ``A[row[e], col[e]] += coef[e]`` (duplicates summed) and the map
    ``inverse`` (E,) from each entry to its stored value."""
    key = row * n_cols + col
    uniq, inverse = torch.unique(key, sorted=True, return_inverse=True)
    values = torch.zeros(uniq.numel(), dtype=coef.dtype, device=coef.device).index_add_(0, inverse, coef)
    rows = torch.div(uniq, n_cols, rounding_mode="floor")
    crow = torch.zeros(n_rows + 1, dtype=torch.int64, device=coef.device)
    crow[1:] = torch.bincount(rows, minlength=n_rows).cumsum(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        A = torch.sparse_csr_tensor(crow, uniq - rows * n_cols, values, (n_rows, n_cols), check_invariants=False)
    return A, inverse


_CPU_CHUNK_ELEMENTS = 1 << 22


def _transposed_product(A: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``A^T grad`` (n_cols x C) dense. On the CPU the sparse kernel allocates about twice its output, which for
    the voxel gradient (X*Y*Z x C) is the largest buffer of the step; there the product is formed in channel
    blocks of <= 4M elements written into one preallocated result."""
    At = A.t().to_sparse_csr()
    if grad.device.type != "cpu":
        return torch.sparse.mm(At, grad)
    n_cols, C = At.shape[0], grad.shape[1]
    block = max(16, _CPU_CHUNK_ELEMENTS // max(n_cols, 1))
    if block >= C:
        return torch.sparse.mm(At, grad)
    out = grad.new_empty((n_cols, C))
    for c0 in range(0, C, block):
        out[:, c0:c0 + block] = torch.sparse.mm(At, grad[:, c0:c0 + block].contiguous())
    return out


class WeightedVoxelSum(torch.autograd.Function):
    """``out[r] = sum_{e: ray[e] = r} coef[e] * voxels[vox[e]]`` (R, C) for E entries: a sparse (R x V) @ dense
    (V x C) product.

    The E entries are coalesced (a ray's consecutive samples share trilinear corners, so about half of them merge)
    into a CSR matrix A and multiplied with the library's sparse kernels (MKL / cuSPARSE). Backward:
    ``grad_voxels = A^T grad_out`` and ``grad_coef[e] = <grad_out[ray[e]], voxels[vox[e]]>`` as a sampled dense-dense
    product on A's pattern (``torch.sparse.sampled_addmm``). No (E, C) temporaries.
    Inputs: coef (E,) float (differentiable), ray_index (E,) int64, voxel_index (E,) int64, voxels (V, C)
    (differentiable), n_rays.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)  # sparse kernels in fp32 under autocast
    def forward(ctx, coef, ray_index, voxel_index, voxels, n_rays):
        voxels = voxels.contiguous()
        A, inverse = _coalesced_csr(coef.detach(), ray_index, voxel_index, n_rays, voxels.shape[0])
        out = torch.sparse.mm(A, voxels) if A._nnz() else voxels.new_zeros((n_rays, voxels.shape[1]))
        ctx.A, ctx.n_rays = A, n_rays
        ctx.save_for_backward(inverse, voxels)
        return out

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        inverse, voxels = ctx.saved_tensors
        A = ctx.A
        grad_coef = grad_vox = None
        grad_out = grad_out.contiguous()
        if A._nnz() == 0:
            zc = torch.zeros_like(inverse, dtype=voxels.dtype) if ctx.needs_input_grad[0] else None
            return zc, None, None, (torch.zeros_like(voxels) if ctx.needs_input_grad[3] else None), None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            if ctx.needs_input_grad[3]:
                grad_vox = _transposed_product(A, grad_out)
            if ctx.needs_input_grad[0]:
                sampled = torch.sparse.sampled_addmm(A, grad_out, voxels.t(), beta=0.0)
                grad_coef = sampled.values()[inverse]
        return grad_coef, None, None, grad_vox, None


def weighted_voxel_sum(coef, ray_index, voxel_index, voxels, n_rays: int) -> torch.Tensor:
    """Functional form of :class:`WeightedVoxelSum`."""
    return WeightedVoxelSum.apply(coef, ray_index, voxel_index, voxels, n_rays)


def render_rays(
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
    early_stop_eps: float = 1e-5,
    return_weights: bool = True,
    sampler: str = "uniform",
) -> RenderResult:
    """Volume-render voxel features along rays (fast path; same arguments and result as
    :func:`~langocc.rendering.reference.render_rays_reference`).

    ``w_i = T_i (1 - exp(-sigma_i delta_i))``, ``T_i = exp(-sum_{j<i} sigma_j delta_j)``, rendered feature
    ``sum_i w_i psi_i``, depth ``sum_i w_i t_i``, opacity ``sum_i w_i``; ``sigma_i = density_scale * density``.
    Samples (uniform / stratified, optionally plus importance samples) come from :func:`.sampling.plan_samples`,
    shared with the reference, so both see the same distances. ``early_stop_eps``: skip feature lookups once
    ``T_i <= eps`` (see module docstring). Gradients flow to
    ``density`` and ``features``. ``features`` stored channels-last (``features.permute(1, 2, 3, 0)``
    contiguous, as :class:`~langocc.model.LangOccNet` returns it) avoids one copy of the volume.
    """
    check_render_inputs(density, features, origins, directions, grid)
    density, features = common_float(density, features)
    R = origins.shape[0]
    C = features.shape[0]
    V = density.numel()
    dtype = density.dtype
    t, delta = plan_samples(density, origins, directions, grid, near, far, n_samples, stratified, generator,
                            importance_samples, density_scale, sampler)
    S = t.shape[1]
    with torch.no_grad():
        points = origins[:, None, :].to(dtype) + t[..., None] * directions[:, None, :].to(dtype)  # (R, S, 3)
        inside = lookup_support(points, grid)
        flat_in = inside.reshape(-1).nonzero().squeeze(1)  # (P_in,) into R*S, ray-major order
        corner_idx, corner_w = trilinear_corners(points.reshape(-1, 3)[flat_in], grid)  # (P_in, 8)
    # 1-2: density at the samples the lookup reaches, dense weights
    dens_in = (density.reshape(V)[corner_idx] * corner_w).sum(dim=1)  # (P_in,)
    sigma = torch.zeros(R * S, dtype=dtype, device=density.device)
    sigma = sigma.index_put((flat_in,), density_scale * dens_in).view(R, S)
    weights, transmittance = weights_from_density(sigma, delta)
    # 3: early termination -> the samples whose features are looked up
    with torch.no_grad():
        alive = transmittance.reshape(-1)[flat_in] > early_stop_eps
        keep = alive.nonzero().squeeze(1)  # into flat_in
        flat_keep = flat_in[keep]
        ray_index = torch.div(flat_keep, S, rounding_mode="floor")
    # 4: fused trilinear lookup + weighting + sum along rays
    coef = weights.reshape(-1)[flat_keep][:, None] * corner_w[keep]  # (P, 8)
    voxels = features.permute(1, 2, 3, 0).reshape(V, C)
    rendered = weighted_voxel_sum(
        coef.reshape(-1),
        ray_index.repeat_interleave(8),
        corner_idx[keep].reshape(-1),
        voxels,
        R,
    )
    return RenderResult(
        features=rendered,
        depth=(weights * t).sum(dim=-1),
        opacity=weights.sum(dim=-1),
        weights=weights if return_weights else None,
        t=t if return_weights else None,
        n_feature_samples=int(flat_keep.numel()),
    )
