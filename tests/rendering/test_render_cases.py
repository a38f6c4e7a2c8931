"""Volume rendering against hand-computed cases (dense reference and fast path)."""
import math

import pytest
import torch

from langocc.config import GridConfig
from langocc.rendering import render_rays, render_rays_reference
from langocc.rendering.sampling import sample_along_rays, trilinear_corners

RENDERERS = [render_rays_reference, render_rays]
GRID = GridConfig(bounds=(0.0, -1.0, -1.0, 10.0, 1.0, 1.0), shape=(50, 10, 10))  # 0.2 m voxels


def _ray_along_x(n=1, y=0.0, z=0.0, dtype=torch.float64):
    o = torch.tensor([[0.0, y, z]] * n, dtype=dtype)
    d = torch.tensor([[1.0, 0.0, 0.0]] * n, dtype=dtype)
    return o, d


@pytest.mark.parametrize("render", RENDERERS)
def test_opaque_slab_stops_ray_at_its_boundary(render):
    density = torch.zeros(GRID.shape, dtype=torch.float64)
    density[30:] = 1.0  # slab from x = 6.0 m to the end of the grid
    feats = torch.zeros((2,) + GRID.shape, dtype=torch.float64)
    feats[0] = 3.0  # constant channel: rendered value = 3 * opacity
    feats[1, :28] = 5.0  # free space well before the slab (up to x = 5.7 m): must not show
    o, d = _ray_along_x()
    n = 2000
    res = render(density, feats, o, d, GRID, near=0.01, far=10.0, n_samples=n, stratified=False,
                 density_scale=1e3)
    step = (10.0 - 0.01) / n
    boundary = 6.0
    # trilinear interpolation ramps the density up over the half voxel before the boundary
    assert boundary - 0.1 - step <= res.depth.item() <= boundary + step
    assert res.opacity.item() == pytest.approx(1.0, abs=1e-9)
    assert res.features[0, 0].item() == pytest.approx(3.0, abs=0.1)
    assert res.features[0, 1].item() < 1e-6


@pytest.mark.parametrize("render", RENDERERS)
def test_constant_density_matches_closed_form(render):
    sigma, near, far, n = 0.3, 0.5, 9.5, 30
    density = torch.full(GRID.shape, sigma, dtype=torch.float64)
    feats = torch.ones((1,) + GRID.shape, dtype=torch.float64)
    o, d = _ray_along_x()
    res = render(density, feats, o, d, GRID, near=near, far=far, n_samples=n, stratified=False)
    delta = (far - near) / n
    t = [near + (i + 0.5) * delta for i in range(n)]
    w = [math.exp(-sigma * delta * i) * (1 - math.exp(-sigma * delta)) for i in range(n)]
    assert res.weights[0].tolist() == pytest.approx(w, abs=1e-12)
    assert res.opacity.item() == pytest.approx(1 - math.exp(-sigma * (far - near)), abs=1e-12)
    assert res.depth.item() == pytest.approx(sum(wi * ti for wi, ti in zip(w, t)), abs=1e-12)
    assert res.features[0, 0].item() == pytest.approx(sum(w), abs=1e-12)


@pytest.mark.parametrize("render", RENDERERS)
def test_empty_space_and_rays_outside_the_grid_get_zero_weight(render):
    density = torch.zeros(GRID.shape, dtype=torch.float64)
    feats = torch.randn((4,) + GRID.shape, dtype=torch.float64)
    o, d = _ray_along_x(3)
    res = render(density, feats, o, d, GRID, near=0.1, far=9.0, n_samples=50, stratified=True,
                 generator=torch.Generator().manual_seed(0))
    assert torch.all(res.weights == 0) and torch.all(res.features == 0) and torch.all(res.opacity == 0)
    # full density, but the ray passes above the grid (z = 2 > z_max = 1)
    full = torch.ones(GRID.shape, dtype=torch.float64)
    o2, d2 = _ray_along_x(2, z=2.0)
    res2 = render(full, feats, o2, d2, GRID, near=0.1, far=9.0, n_samples=50, stratified=False)
    assert torch.all(res2.weights == 0) and torch.all(res2.features == 0) and torch.all(res2.depth == 0)


@pytest.mark.parametrize("render", RENDERERS)
def test_weights_sum_to_one_minus_final_transmittance(render):
    gen = torch.Generator().manual_seed(3)
    density = torch.rand(GRID.shape, generator=gen, dtype=torch.float64)
    feats = torch.randn((3,) + GRID.shape, generator=gen, dtype=torch.float64)
    R = 40
    o = torch.zeros(R, 3, dtype=torch.float64)
    o[:, 0] = 1.0
    d = torch.randn(R, 3, generator=gen, dtype=torch.float64)
    d[:, 0] = d[:, 0].abs() * 4
    d = d / d.norm(dim=1, keepdim=True)
    res = render(density, feats, o, d, GRID, near=0.05, far=12.0, n_samples=64, stratified=True,
                 generator=torch.Generator().manual_seed(9), density_scale=2.0)
    # independent evaluation of sigma at the same samples: corner gather (no grid_sample)
    t, delta = sample_along_rays(R, 0.05, 12.0, 64, True, torch.Generator().manual_seed(9), dtype=torch.float64)
    pts = o[:, None] + t[..., None] * d[:, None]
    idx, wts = trilinear_corners(pts.reshape(-1, 3), GRID)
    lo, hi = torch.tensor(GRID.bounds[:3], dtype=torch.float64), torch.tensor(GRID.bounds[3:], dtype=torch.float64)
    inside = ((pts >= lo) & (pts <= hi)).all(-1).reshape(-1)
    sigma = 2.0 * (density.reshape(-1)[idx] * wts).sum(1) * inside
    T_final = torch.exp(-(sigma.view(R, 64) * delta).sum(1))
    assert torch.allclose(res.opacity, 1 - T_final, atol=1e-10)
    assert torch.allclose(res.weights.sum(1), res.opacity, atol=1e-12)
    assert torch.all(res.weights >= 0)


def test_stratified_samples_stay_in_their_bins_and_follow_the_generator():
    t1, delta = sample_along_rays(5, 1.0, 11.0, 10, True, torch.Generator().manual_seed(1))
    t2, _ = sample_along_rays(5, 1.0, 11.0, 10, True, torch.Generator().manual_seed(1))
    assert torch.equal(t1, t2)
    lo = 1.0 + torch.arange(10.0)
    assert torch.all(t1 >= lo) and torch.all(t1 <= lo + 1.0)
    assert torch.allclose(delta, torch.ones_like(delta))
    tm, _ = sample_along_rays(2, 1.0, 11.0, 10, False)
    assert torch.allclose(tm[0], lo + 0.5)
    with pytest.raises(ValueError):
        sample_along_rays(2, 5.0, 1.0, 10, False)


def test_shape_contract_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\(3, 3, 3\)"):
        render_rays(torch.zeros(3, 3, 3), torch.zeros(1, 50, 10, 10), torch.zeros(1, 3), torch.zeros(1, 3), GRID,
                    0.1, 1.0, 4)


def test_importance_samples_follow_the_coarse_weights_and_tile_the_interval():
    from langocc.rendering.sampling import importance_resample, intervals_from_sorted, plan_samples

    t, _ = sample_along_rays(2, 0.0, 10.0, 10, False)
    w = torch.zeros(2, 10)
    w[0, 3] = 1.0  # all weight in the bin [3, 4]
    fine = importance_resample(t, w, 0.0, 10.0, 64, stratified=True, generator=torch.Generator().manual_seed(0))
    assert ((fine[0] >= 3.0) & (fine[0] <= 4.0)).float().mean() > 0.99
    assert fine[1].min() >= 0.0 and fine[1].max() <= 10.0 and fine[1].std() > 2.0  # no weight: ~uniform
    ts = torch.sort(torch.cat([t, fine], 1), 1).values
    assert torch.allclose(intervals_from_sorted(ts, 0.0, 10.0).sum(1), torch.full((2,), 10.0))
    # through plan_samples: a slab puts the extra samples at the slab
    density = torch.zeros(GRID.shape)
    density[30:] = 1.0
    o, d = _ray_along_x(dtype=torch.float32)
    t_all, delta = plan_samples(density, o, d, GRID, 0.05, 9.95, 20, False, importance_samples=30, density_scale=20.0)
    assert t_all.shape == (1, 50) and torch.all(t_all[0, 1:] >= t_all[0, :-1])
    assert ((t_all[0] > 5.5) & (t_all[0] < 7.0)).sum() >= 25
    assert delta.sum().item() == pytest.approx(9.9, abs=1e-4)
