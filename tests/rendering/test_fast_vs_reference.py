"""The fast renderer computes the same function as the dense reference: values and gradients (1e-4),
plus torch.autograd.gradcheck of both on small float64 inputs."""
import pytest
import torch

from langocc.config import GridConfig
from langocc.rendering import render_rays, render_rays_reference
from langocc.rendering.fast import weighted_voxel_sum

GRID = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(20, 20, 4))


def _scene(dtype, R=300, C=16, seed=0, dense=4.0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(GRID.shape, generator=g, dtype=dtype) * 2 - 1
    logits[:, :, 0] += dense  # an opaque-ish "ground" layer
    density = torch.sigmoid(logits).requires_grad_(True)
    feats = torch.randn((C,) + GRID.shape, generator=g, dtype=dtype).requires_grad_(True)
    o = torch.zeros(R, 3, dtype=dtype)
    o[:, 2] = 0.6
    d = torch.randn(R, 3, generator=g, dtype=dtype)
    d[:, 2] = d[:, 2] * 0.3 - 0.05
    d = d / d.norm(dim=1, keepdim=True)
    return density, feats, o, d


def _loss_and_grads(render, density, feats, o, d, **kw):
    res = render(density, feats, o, d, GRID, near=0.05, far=20.0, n_samples=96, stratified=True,
                 generator=torch.Generator().manual_seed(5), **kw)
    target = torch.randn(res.features.shape, generator=torch.Generator().manual_seed(6), dtype=res.features.dtype)
    loss = ((torch.nn.functional.normalize(res.features, dim=-1) - target) ** 2).sum() + 0.1 * res.depth.sum()
    g_d, g_f = torch.autograd.grad(loss, [density, feats])
    return res, g_d, g_f


def test_fast_matches_reference_values_and_gradients():
    density, feats, o, d = _scene(torch.float32)
    ref, gd_ref, gf_ref = _loss_and_grads(render_rays_reference, density, feats, o, d, density_scale=2.0)
    fast, gd_fast, gf_fast = _loss_and_grads(render_rays, density, feats, o, d, density_scale=2.0)
    # the test must exercise the skipping: many samples leave the grid or come after termination
    assert fast.n_feature_samples < 0.6 * ref.n_feature_samples
    for a, b in [(ref.features, fast.features), (ref.depth, fast.depth), (ref.opacity, fast.opacity),
                 (gd_ref, gd_fast), (gf_ref, gf_fast)]:
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max().item()


def test_fast_with_zero_eps_is_exact_in_float64():
    density, feats, o, d = _scene(torch.float64, R=100, C=5, seed=1)
    ref, gd_ref, gf_ref = _loss_and_grads(render_rays_reference, density, feats, o, d)
    fast, gd_fast, gf_fast = _loss_and_grads(render_rays, density, feats, o, d, early_stop_eps=0.0)
    for a, b in [(ref.features, fast.features), (ref.depth, fast.depth), (gd_ref, gd_fast), (gf_ref, gf_fast)]:
        assert torch.allclose(a, b, atol=1e-10, rtol=1e-9)


@pytest.mark.parametrize("render", [render_rays_reference, render_rays])
def test_gradcheck_small_float64(render):
    grid = GridConfig(bounds=(-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), shape=(4, 4, 3))
    g = torch.Generator().manual_seed(0)
    density = (torch.rand(grid.shape, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(True)
    feats = torch.randn((2,) + grid.shape, generator=g, dtype=torch.float64).requires_grad_(True)
    o = torch.tensor([[-1.5, -1.2, 0.1], [0.0, 0.0, 0.0], [1.0, -1.0, -0.5]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0.7, 0.1], [0.2, 1.0, -0.3], [-1.0, 0.4, 0.6]], dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    kw = dict(early_stop_eps=0.0) if render is render_rays else {}

    def fn(dens, f):
        r = render(dens, f, o, d, grid, near=0.1, far=4.0, n_samples=13, stratified=True,
                   generator=torch.Generator().manual_seed(2), density_scale=1.5, **kw)
        return r.features, r.depth, r.opacity

    assert torch.autograd.gradcheck(fn, (density, feats), eps=1e-6, atol=1e-6)


def test_gradcheck_weighted_voxel_sum():
    g = torch.Generator().manual_seed(0)
    coef = torch.rand(17, generator=g, dtype=torch.float64, requires_grad=True)
    rays = torch.randint(0, 4, (17,), generator=g)
    vox = torch.randint(0, 6, (17,), generator=g)
    voxels = torch.randn(6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c, v: weighted_voxel_sum(c, rays, vox, v, 4), (coef, voxels))
    dense = torch.zeros(4, 6, dtype=torch.float64).index_put((rays, vox), coef.detach(), accumulate=True)
    assert torch.allclose(weighted_voxel_sum(coef, rays, vox, voxels, 4), dense @ voxels)


def test_channel_blocked_voxel_gradient_matches(monkeypatch):
    """The CPU path forms A^T grad in channel blocks when the volume is large; force blocks on a small case."""
    import langocc.rendering.fast as fast

    g = torch.Generator().manual_seed(1)
    coef = torch.rand(300, generator=g, dtype=torch.float64, requires_grad=True)
    rays = torch.randint(0, 20, (300,), generator=g)
    vox = torch.randint(0, 50, (300,), generator=g)
    voxels = torch.randn(50, 40, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(20, 40, generator=g, dtype=torch.float64)
    (weighted_voxel_sum(coef, rays, vox, voxels, 20) * upstream).sum().backward()
    full = voxels.grad.clone()
    voxels.grad = None
    monkeypatch.setattr(fast, "_CPU_CHUNK_ELEMENTS", 50 * 16)  # blocks of 16 channels: 16 + 16 + 8
    (weighted_voxel_sum(coef, rays, vox, voxels, 20) * upstream).sum().backward()
    assert torch.allclose(voxels.grad, full, atol=1e-12)
    dense = torch.zeros(20, 50, dtype=torch.float64).index_put((rays, vox), coef.detach(), accumulate=True)
    assert torch.allclose(full, dense.T @ upstream, atol=1e-12)


def test_fast_matches_reference_with_importance_samples():
    density, feats, o, d = _scene(torch.float32, R=200, C=8, seed=2)
    ref, gd_ref, gf_ref = _loss_and_grads(render_rays_reference, density, feats, o, d, importance_samples=48)
    fast, gd_fast, gf_fast = _loss_and_grads(render_rays, density, feats, o, d, importance_samples=48)
    assert ref.t.shape == (200, 96 + 48) and torch.equal(ref.t, fast.t)
    for a, b in [(ref.features, fast.features), (ref.depth, fast.depth), (gd_ref, gd_fast), (gf_ref, gf_fast)]:
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max().item()
