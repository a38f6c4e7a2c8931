"""Training-step rendering from the factored feature volume (render.fast) == the dense reference (the head at every
voxel, render_rays_reference): rendered features, depth, opacity, loss and every parameter gradient within 1e-4."""
import copy

import pytest
import torch

from langocc.config import load_config
from langocc.losses import cos_guided_mse, ray_weights_from_opacity
from langocc.model import LangOccNet, VoxelOutputs
from langocc.rendering import render_outputs

from fixtures.model import rig_inputs_and_rays, ring_cameras

torch.set_num_threads(2)



def _step(net, cfg, fast, images, K, T, origins, dirs, target):
    """What Trainer.loss_of does for one sample, then backward: (rendered result, loss, {param: grad})."""
    cfg = copy.deepcopy(cfg)
    cfg.render.fast = fast
    net.zero_grad(set_to_none=True)
    torch.manual_seed(5)  # the same dropout draws in both steps (the paper's depth net has an ASPP with dropout)
    out = net(images, K, T)
    res = render_outputs(out, [origins], [dirs], cfg.grid, cfg.render, training=True,
                         generator=torch.Generator().manual_seed(3))[0]
    loss = cos_guided_mse(res.features, target, ray_weights_from_opacity(res.opacity))
    (loss + 0.01 * res.depth.mean()).backward()
    return res, loss, {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("rgb,authors", [(False, False), (True, False), (False, True)])
def test_factored_fast_step_matches_dense_reference(rgb, authors):
    """``authors``: the paper preset's per-voxel normalised features, proposal sampler and corner-aligned lookup."""
    cfg = load_config("tiny")
    cfg.model.feature_dim = 12
    cfg.model.rgb_head = rgb
    cfg.model.normalize_voxel_features = authors
    cfg.grid.lookup = "bounds" if authors else "centres"
    cfg.render.sampler = "proposal" if authors else "uniform"
    cfg.render.n_samples, cfg.render.importance_samples = (12, 24) if authors else (24, 0)
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    with torch.no_grad():  # a mostly transparent volume, so rays travel and many samples carry features
        net.density_head.net[-1].bias.fill_(-2.0)
    H, W = cfg.model.image_size
    R, L = 200, net.feature_dim
    (images, K, T), origins, dirs, target = rig_inputs_and_rays(H, W, 3, R, L)

    ref, loss_ref, g_ref = _step(net, cfg, False, images, K, T, origins, dirs, target)
    fast, loss_fast, g_fast = _step(net, cfg, True, images, K, T, origins, dirs, target)
    assert ref.n_feature_samples == R * 24 and fast.n_feature_samples < ref.n_feature_samples
    assert fast.features.shape == ref.features.shape == (R, L)
    for a, b in [(ref.features, fast.features), (ref.depth, fast.depth), (ref.opacity, fast.opacity),
                 (loss_ref, loss_fast)]:
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (a - b).abs().max().item()
    assert g_ref.keys() == g_fast.keys() and "feature_head.net.2.weight" in g_fast
    for name in g_ref:
        a, b = g_ref[name], g_fast[name]
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4), (name, (a - b).abs().max().item())
    assert g_fast["feature_head.net.2.weight"].abs().sum() > 0
    if authors:
        dense = net(images, K, T).features
        assert torch.allclose(dense.norm(dim=1), torch.ones(()), atol=1e-5)  # F.normalize per voxel


def test_voxel_outputs_factored_features_and_projection():
    g = torch.Generator().manual_seed(0)
    proj = torch.nn.Linear(4, 6)
    z = torch.randn(2, 3, 5, 2, 4, generator=g)  # (B, X, Y, Z, K)
    basis = torch.cat([z, torch.ones(2, 3, 5, 2, 1)], -1).permute(0, 4, 1, 2, 3)
    out = VoxelOutputs(torch.rand(2, 3, 5, 2, generator=g), basis=basis, projection=proj)
    assert out.factored and out.is_finite() and not out.formed
    dense = proj(z).permute(0, 4, 1, 2, 3)
    assert torch.allclose(out.features, dense) and out.formed and out.features.permute(0, 2, 3, 4, 1).is_contiguous()
    # projecting a weighted sum of basis rows == the weighted sum of the dense features (weights need not sum to 1)
    w = torch.rand(7, 30, generator=g)
    rows = basis[0].permute(1, 2, 3, 0).reshape(30, 5)
    assert torch.allclose(out.project(w @ rows), w @ dense[0].permute(1, 2, 3, 0).reshape(30, 6), atol=1e-5)
    out.features = dense * 2  # assigning features replaces the factored form
    assert not out.factored and torch.equal(out.features, dense * 2)
    bad = VoxelOutputs(out.density, basis=basis * float("nan"), projection=proj)
    assert not bad.is_finite()
    with pytest.raises(ValueError):
        VoxelOutputs(out.density)


def test_lazy_features_follow_the_grad_mode_of_the_forward():
    cfg = load_config("tiny")
    cfg.model.feature_dim = 5
    net = LangOccNet(cfg).eval()
    H, W = cfg.model.image_size
    K, T = ring_cameras(2, H, W)
    with torch.no_grad():
        out = net(torch.rand(1, 2, 3, H, W), K, T)
    assert not out.features.requires_grad  # accessed outside no_grad, still no graph
    assert out.features.shape == (1, 5, 20, 20, 4)
    dens, feats = net.query(torch.zeros(1, 3, 3))
    assert feats.shape == (1, 3, 5)
