"""The authors' ray sampling (``render.sampler: proposal``, 50 -> 100) and grid lookup (``grid.lookup: bounds``),
beside ours: each pins what the option does (docs/model.md, "The paper preset and the authors' code")."""
import dataclasses

import pytest
import torch

from langocc.config import GridConfig, load_config
from langocc.model.langocc_net import query_volume
from langocc.model import VoxelOutputs
from langocc.rendering import render_rays, render_rays_reference
from langocc.rendering.sampling import (grid_sample_coords, lookup_support, plan_samples, points_to_voxel_coords,
                                        proposal_intervals, trilinear_corners)

WALL = GridConfig(bounds=(-40.0, -2.0, -2.0, 40.0, 2.0, 2.0), shape=(200, 10, 10))


def _wall_density(depth: float) -> torch.Tensor:
    """Density 1 (the sigmoid's maximum, 1 / m) in every voxel from x = ``depth`` on, 0 in front of it."""
    d = torch.zeros(WALL.shape)
    d[int((depth - WALL.bounds[0]) / WALL.voxel_size[0]):] = 1.0
    return d


def test_proposal_on_a_uniform_cdf_gives_equal_intervals_shifted_by_one_jitter_per_ray():
    edges = torch.tensor([[0.05, 40.0]]).expand(3, 2)
    cdf = torch.tensor([[0.0, 1.0]]).expand(3, 2)
    mid = proposal_intervals(edges, cdf, 50, stratified=False)
    assert mid.shape == (3, 51)
    assert torch.allclose(mid[0], torch.linspace(0.05, 40.0, 51), atol=1e-5)
    jit = proposal_intervals(edges, cdf, 50, stratified=True, generator=torch.Generator().manual_seed(0))
    widths = jit[:, 1:] - jit[:, :-1]
    step = (40.0 - 0.05) / 50
    # interior intervals are all one step wide; the first and last are clipped at near / far (and leave a gap of
    # up to half a step there, as nerfacc's)
    assert torch.allclose(widths[:, 1:-1], torch.full_like(widths[:, 1:-1], step), atol=1e-4)
    assert (widths[:, [0, -1]] <= step + 1e-5).all()
    assert ((jit[:, 0] >= 0.05) & (jit[:, 0] <= 0.05 + 0.5 * step + 1e-5)).all()
    assert ((jit[:, -1] <= 40.0) & (jit[:, -1] >= 40.0 - 0.5 * step - 1e-5)).all()
    shift = jit[:, 1] - (0.05 + step)  # one shift per ray, different between rays
    assert shift.unique().numel() == 3


def test_proposal_sampler_puts_the_100_rendered_samples_on_a_wall_at_a_known_depth():
    depth = 20.2
    density = _wall_density(depth)
    R = 64
    o = torch.zeros(R, 3)
    d = torch.zeros(R, 3)
    d[:, 0] = 1.0
    t, delta = plan_samples(density, o, d, WALL, 0.05, 40.0, 50, True, torch.Generator().manual_seed(1),
                            importance_samples=100, sampler="proposal")
    assert t.shape == delta.shape == (R, 100)  # only the importance samples are rendered
    assert (delta > 0).all() and (t[:, 1:] > t[:, :-1]).all()
    # weights ~ exp(-(t - depth)) behind the surface: 95 % of them within 3 m; a uniform 100 would put 8 % there
    near_wall = ((t > depth - 0.8) & (t < depth + 3.0)).float().mean(dim=1)
    assert (near_wall > 0.85).all(), near_wall.min()
    res = render_rays_reference(density, torch.ones(1, *WALL.shape), o, d, WALL, 0.05, 40.0, 50, stratified=True,
                                generator=torch.Generator().manual_seed(1), importance_samples=100,
                                sampler="proposal")
    assert torch.allclose(res.depth / res.opacity, torch.full((R,), depth + 1.0), atol=0.4)


def test_proposal_sampler_leaves_the_unclaimed_mass_in_the_last_coarse_interval():
    """A transparent ray: the CDF 1 - [T_0..T_49, 0] is 0 up to the last coarse interval, so every fine sample
    lands in it (nerfacc's PropNetEstimator does the same)."""
    o, d = torch.zeros(4, 3), torch.tensor([[1.0, 0.0, 0.0]]).expand(4, 3)
    t, _ = plan_samples(torch.zeros(WALL.shape), o, d, WALL, 0.05, 40.0, 50, False, importance_samples=100,
                        sampler="proposal")
    assert (t > 40.0 - (40.0 - 0.05) / 50 - 1e-4).all()


def test_uniform_sampler_with_importance_samples_renders_both_sets():
    o, d = torch.zeros(2, 3), torch.tensor([[1.0, 0.0, 0.0]]).expand(2, 3)
    t, _ = plan_samples(_wall_density(10.2), o, d, WALL, 0.05, 40.0, 50, False, importance_samples=100)
    assert t.shape == (2, 150)
    with pytest.raises(ValueError, match="render.sampler"):
        plan_samples(_wall_density(10.2), o, d, WALL, 0.05, 40.0, 50, False, sampler="nerf")


def test_bounds_lookup_puts_voxel_0_on_the_lower_bound_and_the_last_voxel_on_the_upper():
    grid = GridConfig(bounds=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), shape=(200, 200, 16), lookup="bounds")
    ours = dataclasses.replace(grid, lookup="centres")
    lo, hi = torch.tensor([[-40.0, -40.0, -1.0]]), torch.tensor([[40.0, 40.0, 5.4]])
    assert torch.allclose(points_to_voxel_coords(lo, grid), torch.zeros(1, 3))
    assert torch.allclose(points_to_voxel_coords(hi, grid), torch.tensor([[199.0, 199.0, 15.0]]))
    # voxel 0's position in z: the authors' -1.0 m, the Occ3D centre -0.8 m
    z0 = torch.tensor([[0.0, 0.0, -0.8]])
    assert torch.allclose(points_to_voxel_coords(z0, ours)[0, 2], torch.tensor(0.0), atol=1e-6)
    assert points_to_voxel_coords(z0, grid)[0, 2] == pytest.approx(0.2 / 6.4 * 15, abs=1e-5)
    # grid_sample coordinates: 2 (p - min) / (max - min) - 1
    g = grid_sample_coords(torch.tensor([[0.0, 20.0, 5.4]]), grid)
    assert torch.allclose(g, torch.tensor([[1.0, 0.5, 0.0]]))  # (z, y, x) order


def test_bounds_lookup_is_zero_padded_and_both_renderers_agree():
    grid = GridConfig(bounds=(-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), shape=(8, 8, 4), lookup="bounds")
    gen = torch.Generator().manual_seed(0)
    density = torch.rand(grid.shape, generator=gen)
    feats = torch.randn((3,) + grid.shape, generator=gen)
    # the renderer's lookup: a point one half spacing beyond the upper x bound still sees half of the last voxel
    spacing = 8.0 / 7
    p = torch.tensor([[4.0 + 0.5 * spacing, 0.0, 0.0]])
    assert bool(lookup_support(p, grid)[0])
    idx, w = trilinear_corners(p, grid)
    assert w.sum() == pytest.approx(0.5, abs=1e-5)
    # the point readout (evaluation) reads voxel centres with zero padding, as the authors' evaluation script
    out = VoxelOutputs(density[None], feats[None])
    centre = torch.tensor([[[-4.0 + 0.5, -4.0 + 0.5, -1.0 + 0.25]]])
    dens, f = query_volume(out, centre, grid)
    assert torch.allclose(dens[0, 0], density[0, 0, 0]) and torch.allclose(f[0, 0], feats[:, 0, 0, 0])
    rim = torch.tensor([[[-4.0 + 0.25, -4.0 + 0.5, -1.0 + 0.25]]])  # half way from the first centre to the bound
    dens, f = query_volume(out, rim, grid)
    assert torch.allclose(dens[0, 0], 0.75 * density[0, 0, 0]) and torch.allclose(f[0, 0], 0.75 * feats[:, 0, 0, 0])
    ours = query_volume(out, rim, dataclasses.replace(grid, lookup="centres"))
    assert torch.allclose(ours[0][0, 0], density[0, 0, 0])  # border padding
    o = torch.zeros(50, 3)
    d = torch.nn.functional.normalize(torch.randn(50, 3, generator=gen), dim=1)
    kw = dict(near=0.05, far=8.0, n_samples=40, stratified=False)
    ref = render_rays_reference(density, feats, o, d, grid, **kw)
    fast = render_rays(density, feats, o, d, grid, early_stop_eps=0.0, **kw)
    assert torch.allclose(ref.features, fast.features, atol=1e-5)
    assert torch.allclose(ref.depth, fast.depth, atol=1e-5)


def test_paper_preset_uses_the_authors_sampler_lookup_and_ray_filter():
    cfg = load_config("paper")
    assert (cfg.render.sampler, cfg.render.n_samples, cfg.render.importance_samples) == ("proposal", 50, 100)
    assert cfg.grid.lookup == "bounds"
    assert cfg.data.ray_filter == "range"
    assert (cfg.data.rays_per_sample, cfg.data.rays_per_sample_reduced) == (8192, 14336)
    assert cfg.model.head_activation == "relu" and cfg.model.normalize_voxel_features
