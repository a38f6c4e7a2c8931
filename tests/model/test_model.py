"""LangOccNet: output shapes for paper and CPU-like configs, any grid / image size / feature dim, query()."""
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from langocc.config import ExperimentConfig, GridConfig, ModelConfig, load_config
from langocc.geometry import scale_intrinsics, voxel_centres
from langocc.model import ENCODERS, LangOccNet, VoxelOutputs, register_encoder
from langocc.model.heads import sh_basis, sh_to_rgb
from langocc.model.langocc_net import resize_inputs

torch.set_num_threads(2)


def _cams(B, N, H, W, dtype=torch.float32):
    K = torch.tensor([[0.8 * W, 0.0, W / 2 - 0.5], [0.0, 0.8 * W, H / 2 - 0.5], [0.0, 0.0, 1.0]], dtype=dtype)
    T = torch.eye(4, dtype=dtype).repeat(B, N, 1, 1)
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=dtype)
    for n in range(N):
        a = torch.tensor(2 * torch.pi * n / N, dtype=dtype)
        Rz = torch.tensor([[torch.cos(a), -torch.sin(a), 0.0], [torch.sin(a), torch.cos(a), 0.0], [0.0, 0.0, 1.0]])
        T[:, n, :3, :3] = Rz @ base
        T[:, n, :3, 3] = torch.tensor([1.0, 0.0, 1.6])
    return K.repeat(B, N, 1, 1), T


def _cpu_like(**over):
    m = dict(backbone="resnet18", pretrained=False, image_size=(64, 176), neck_channels=32, depth_bins=(1.0, 41.0, 2.0),
             lift_channels=8, decoder_channels=(8, 16, 32), decoder_out=32, head_hidden=32, head_layers=2,
             feature_dim=24)
    m.update(over)
    return ModelConfig(**m)


def test_cpu_like_forward_shapes_ranges_and_gradients():
    grid = GridConfig(shape=(100, 100, 8))
    net = LangOccNet(_cpu_like(), grid)
    B, N = 2, 1
    K, T = _cams(B, N, 64, 176)
    out = net(torch.rand(B, N, 3, 64, 176), K, T)
    assert isinstance(out, VoxelOutputs)
    assert out.density.shape == (B, 100, 100, 8) and out.features.shape == (B, 24, 100, 100, 8)
    assert out.density.min() >= 0 and out.density.max() <= 1
    assert out.features.permute(0, 2, 3, 4, 1).is_contiguous()  # channels-last storage for the renderer
    (out.density.mean() + out.features.pow(2).mean()).backward()
    for name in ("encoder.backbone.stem.0.weight", "encoder.depth_net.3.weight", "decoder.out.0.weight",
                 "density_head.net.0.weight", "feature_head.net.4.weight"):
        p = dict(net.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_any_grid_shape_image_size_and_feature_dim():
    grid = GridConfig(bounds=(-10.0, -6.0, -1.0, 12.0, 8.0, 3.0), shape=(37, 23, 5))
    net = LangOccNet(_cpu_like(feature_dim=7, image_size=(48, 96), decoder_channels=(8, 16)), grid).eval()
    K, T = _cams(1, 2, 90, 160)  # other size than image_size: resized inside, K rescaled
    with torch.no_grad():
        out = net(torch.rand(1, 2, 3, 90, 160), K, T)
    assert out.density.shape == (1, 37, 23, 5) and out.features.shape == (1, 7, 37, 23, 5)


def test_resize_rescales_intrinsics_like_geometry():
    K, _ = _cams(1, 1, 90, 160, dtype=torch.float64)
    imgs, K2 = resize_inputs(torch.rand(1, 1, 3, 90, 160, dtype=torch.float64), K, (45, 40))
    assert imgs.shape == (1, 1, 3, 45, 40)
    assert torch.allclose(K2[0, 0], torch.tensor(scale_intrinsics(K[0, 0].numpy(), 40 / 160, 45 / 90)))


def test_rgb_head_variant():
    grid = GridConfig(shape=(20, 20, 4))
    net = LangOccNet(_cpu_like(rgb_head=True, sh_degree=2), grid)
    K, T = _cams(1, 2, 64, 176)
    out = net(torch.rand(1, 2, 3, 64, 176), K, T)
    assert out.features.shape == (1, 27, 20, 20, 4)
    d = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    rgb = net.features_to_rgb(torch.randn(5, 27), d)
    assert rgb.shape == (5, 3) and torch.all((rgb > 0) & (rgb < 1))
    # degree 0: the colour does not depend on the view direction
    sh0 = torch.randn(1, 3).repeat(2, 1)
    two_dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    c = sh_to_rgb(sh0, two_dirs, 0)
    assert torch.allclose(c[0], c[1])
    # orthonormality of the real SH basis (Monte-Carlo over the sphere)
    dirs = torch.nn.functional.normalize(torch.randn(200000, 3, dtype=torch.float64), dim=-1)
    Y = sh_basis(dirs, 3)
    gram = 4 * torch.pi * Y.T @ Y / dirs.shape[0]
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.03)
    with pytest.raises(ValueError):
        LangOccNet(_cpu_like(), grid).features_to_rgb(torch.randn(5, 27), d)


def test_query_trilinear_at_voxel_centres_and_zero_density_outside():
    grid = GridConfig(bounds=(0.0, 0.0, 0.0, 4.0, 3.0, 2.0), shape=(4, 3, 2))
    net = LangOccNet(_cpu_like(), grid)
    g = torch.Generator().manual_seed(0)
    out = VoxelOutputs(density=torch.rand(1, 4, 3, 2, generator=g), features=torch.randn(1, 5, 4, 3, 2, generator=g))
    centres = torch.tensor([[[0.5, 0.5, 0.5], [3.5, 2.5, 1.5], [1.5, 0.5, 1.5]]])
    dens, feats = net.query(centres, out)
    assert torch.allclose(dens[0], torch.stack([out.density[0, 0, 0, 0], out.density[0, 3, 2, 1],
                                                out.density[0, 1, 0, 1]]), atol=1e-6)
    assert torch.allclose(feats[0, 2], out.features[0, :, 1, 0, 1], atol=1e-6)
    mid = torch.tensor([[[1.0, 0.5, 0.5]]])  # half-way between voxels (0,0,0) and (1,0,0)
    d_mid, _ = net.query(mid, out)
    assert d_mid[0, 0].item() == pytest.approx(0.5 * (out.density[0, 0, 0, 0] + out.density[0, 1, 0, 0]).item(), abs=1e-6)
    d_out, f_out = net.query(torch.tensor([[[5.0, 1.0, 1.0], [-0.1, 1.0, 1.0]]]), out)
    assert torch.all(d_out == 0) and f_out.shape == (1, 2, 5)
    with pytest.raises(ValueError):
        net.query(torch.zeros(1, 3, 3))  # no forward yet
    K, T = _cams(1, 1, 64, 176)
    with torch.no_grad():
        last = net.eval()(torch.rand(1, 1, 3, 64, 176), K, T)
    d_last, _ = net.query(centres)  # the outputs of the last inference forward
    assert torch.allclose(d_last[0, 0], last.density[0, 0, 0, 0])


def test_encoder_is_pluggable():
    class MeanColourEncoder(torch.nn.Module):
        """Test encoder: the mean image colour of all cameras, broadcast over the grid."""

        def __init__(self, model, grid):
            super().__init__()
            self.grid, self.out_channels = grid, 3
            self.scale = torch.nn.Parameter(torch.ones(1))

        def forward(self, images, K, T):
            colour = images.mean(dim=(1, 3, 4)) * self.scale  # (B, 3)
            return colour[:, :, None, None, None].expand(-1, -1, *self.grid.shape).contiguous()

    register_encoder("mean_colour_test", MeanColourEncoder)
    try:
        grid = GridConfig(shape=(10, 10, 2))
        net = LangOccNet(_cpu_like(encoder="mean_colour_test"), grid)
        K, T = _cams(1, 2, 64, 176)
        assert net(torch.rand(1, 2, 3, 64, 176), K, T).features.shape == (1, 24, 10, 10, 2)
        with pytest.raises(ValueError, match="unknown encoder"):
            LangOccNet(_cpu_like(encoder="nope"), grid)
    finally:
        ENCODERS.pop("mean_colour_test")


def test_missing_imagenet_weights_fall_back_to_random_with_a_warning(caplog):
    from langocc.model.backbone import ResNetBackbone, _local_imagenet_state

    state, path = _local_imagenet_state("resnet18")
    if state is not None:
        pytest.skip(f"ImageNet weights are cached at {path}")
    with caplog.at_level(logging.WARNING):
        bb = ResNetBackbone("resnet18", pretrained=True)
    assert not bb.pretrained_loaded and "random init" in caplog.text
    with pytest.raises(ValueError, match="unknown backbone"):
        ResNetBackbone("vgg11")


def test_paper_config_structure():
    cfg = load_config("paper")
    assert isinstance(cfg, ExperimentConfig)
    net = LangOccNet(cfg)
    assert net.encoder.n_depth == 88 and net.encoder.out_channels == 32
    assert net.feature_dim == 512 and tuple(net.grid.shape) == (200, 200, 16)
    assert sum(isinstance(m, torch.nn.Linear) for m in net.density_head.modules()) == 4  # 3 hidden x 256 + out
    with torch.no_grad():  # neck output at stride 16 for the 256x704 input: 16 x 44 cells
        feat = net.encoder.neck(net.encoder.backbone(torch.rand(1, 3, 256, 704)))
    assert feat.shape == (1, 256, 16, 44)


@pytest.mark.parametrize("stride", [4, 8, 16, 32])
def test_feature_stride_sets_the_context_map_size_and_only_its_levels_have_weights(stride):
    cfg = load_config("tiny", {"model": {"encoder": "voxel_sampling", "feature_stride": stride, "image_size": [64, 128]}})
    net = LangOccNet(cfg).eval()
    H, W = cfg.model.image_size
    with torch.no_grad():
        ctx = net.encoder.context_maps(torch.rand(1, 2, 3, H, W))
    assert ctx.shape == (1, 2, cfg.model.lift_channels, H // stride, W // stride)
    # the neck fuses the backbone levels from the stride up: a stride-8 model has the laterals of 8, 16 and 32 only,
    # so its parameters (and its checkpoints) are those of a backbone without the stride-4 level
    assert len(net.encoder.neck.lateral) == len([s for s in (4, 8, 16, 32) if s >= stride])
    with pytest.raises(ValueError, match="feature_stride 2"):
        LangOccNet(load_config("tiny", {"model": {"feature_stride": 2}}))


@pytest.mark.slow
def test_paper_config_forward_shapes():
    net = LangOccNet(load_config("paper")).eval()
    K, T = _cams(1, 2, 256, 704)
    with torch.no_grad():
        out = net(torch.rand(1, 2, 3, 256, 704), K, T)
    assert out.density.shape == (1, 200, 200, 16) and out.features.shape == (1, 512, 200, 200, 16)


def test_position_channels_reach_the_decoder_and_let_the_output_depend_on_position():
    from langocc.model.langocc_net import voxel_positions

    pos = voxel_positions((4, 2, 5))
    assert pos.shape == (1, 3, 4, 2, 5)
    assert torch.allclose(pos[0, 0, :, 0, 0], torch.tensor([-0.75, -0.25, 0.25, 0.75]))
    assert torch.allclose(pos[0, 2, 0, 0], torch.tensor([-0.8, -0.4, 0.0, 0.4, 0.8]))
    grid = GridConfig(bounds=(-24.0, -24.0, -1.0, 24.0, 24.0, 2.2), shape=(48, 48, 8))
    K, T = _cams(1, 1, 64, 176)
    spread = {}
    for on in (False, True):
        torch.manual_seed(0)
        net = LangOccNet(_cpu_like(position_channels=on, decoder_channels=(8, 16)), grid).eval()
        first = next(p for p in net.decoder.parameters() if p.ndim == 5)
        assert first.shape[1] == net.encoder.out_channels + (3 if on else 0)
        assert "positions" not in net.state_dict()  # a buffer computed from the grid, not a weight
        # a constant lifted volume: without positions a z level is constant in x, y away from the padded borders
        net.encoder.forward = lambda images, K, T, c=net.encoder.out_channels: torch.ones(1, c, 48, 48, 8)
        with torch.no_grad():
            d = net(torch.zeros(1, 1, 3, 64, 176), K, T).density[0, 18:30, 18:30, 4]
        spread[on] = float(d.max() - d.min())
    assert spread[False] < 1e-6 and spread[True] > 1e-5


@pytest.mark.parametrize("encoder", ["lss", "voxel_sampling"])
def test_image_head_predicts_a_teacher_space_map_per_camera_from_the_lifted_context(encoder):
    grid = GridConfig(shape=(40, 40, 8))
    net = LangOccNet(_cpu_like(encoder=encoder, image_head=True), grid)
    plain = LangOccNet(_cpu_like(encoder=encoder), grid)
    B, N = 2, 3
    K, T = _cams(B, N, 64, 176)
    images = torch.rand(B, N, 3, 64, 176)
    out = net(images, K, T)
    assert out.image_features.shape == (B, N, 24, 4, 11)  # the default feature stride 16 of the 64 x 176 input
    assert plain(images, K, T).image_features is None and "image_head.weight" not in plain.state_dict()
    out.image_features.pow(2).mean().backward()
    for name in ("image_head.weight", "encoder.backbone.stem.0.weight"):  # the gradient reaches the image encoder
        assert dict(net.named_parameters())[name].grad.abs().sum() > 0, name
    # the head reads the very context maps that the encoder lifts
    vol, ctx = net.encoder.encode(images, K, T)
    assert torch.allclose(vol, net.encoder(images, K, T)) and torch.allclose(ctx, net.encoder.context_maps(images))
    ref = torch.einsum("lc,bnchw->bnlhw", net.image_head.weight[:, :, 0, 0], ctx) + net.image_head.bias[:, None, None]
    assert torch.allclose(ref, net(images, K, T).image_features, atol=1e-5)
    with pytest.raises(ValueError, match="rgb_head"):
        LangOccNet(_cpu_like(encoder=encoder, image_head=True, rgb_head=True), grid)


@pytest.mark.parametrize("unit", [False, True])
def test_lifted_image_head_adds_the_2d_heads_prediction_at_each_voxels_projection(unit):
    """psi = h + W_img c + b_img: at a voxel one camera sees, the added term is the 2D head's map sampled
    bilinearly at the voxel centre's projection (computed here from K and T by hand)."""
    grid = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(16, 16, 4))
    over = dict(encoder="voxel_sampling", image_head=True, unit_features=unit, head_hidden=16)
    net = LangOccNet(_cpu_like(lifted_image_head=True, **over), grid).eval()
    plain = LangOccNet(_cpu_like(**over), grid).eval()
    plain.load_state_dict(net.state_dict())
    K, T = _cams(1, 1, 64, 176)
    images = torch.rand(1, 1, 3, 64, 176)
    with torch.no_grad():
        out, ref = net(images, K, T), plain(images, K, T)
    assert not out.factored and ref.factored and out.features.shape == (1, 24, 16, 16, 4)
    centres = torch.from_numpy(voxel_centres(grid.bounds, grid.shape).reshape(-1, 3).astype("float32"))
    cam = (centres - T[0, 0, :3, 3]) @ T[0, 0, :3, :3]  # ego -> camera (R^T (x - t))
    uv = (cam @ K[0, 0].T)[:, :2] / cam[:, 2:]
    seen = (cam[:, 2] > 0.1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 175.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 63.5)
    g = torch.stack([(uv[:, 0] + 0.5) / 176 * 2 - 1, (uv[:, 1] + 0.5) / 64 * 2 - 1], -1)[seen]
    term = torch.nn.functional.grid_sample(out.image_features[0], g[None, None], padding_mode="border",
                                             align_corners=False)[0, :, 0].T
    h = ref.features[0].flatten(1).T[seen]  # the 3D head's own features at the seen voxels, (P, L)
    want = torch.nn.functional.normalize(h + term, dim=-1) if unit else h + term
    assert seen.sum() > 50
    assert torch.allclose(out.features[0].flatten(1).T[seen], want, atol=1e-4)
    unseen = out.features[0].flatten(1).T[~seen]  # no camera: the lifted context is 0, the term is the bias alone
    bias = net.image_head.bias
    h0 = ref.features[0].flatten(1).T[~seen]
    assert torch.allclose(unseen, torch.nn.functional.normalize(h0 + bias, dim=-1) if unit else h0 + bias, atol=1e-5)
    out = net.train()(images, K, T)
    out.features.pow(2).sum().backward()  # the voxel features train the 2D head and the encoder
    for name in ("image_head.weight", "encoder.context.0.weight", "feature_head.net.0.weight"):
        assert dict(net.named_parameters())[name].grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="needs model.image_head=true"):
        LangOccNet(_cpu_like(encoder="voxel_sampling", lifted_image_head=True), grid)
    if unit:  # the LSS volume (depth-weighted context sums) takes the same map: unit, dense features
        lss = LangOccNet(_cpu_like(lifted_image_head=True, **{**over, "encoder": "lss"}), grid).eval()
        with torch.no_grad():
            feats = lss(images, K, T).features
        assert feats.shape == (1, 24, 16, 16, 4) and torch.allclose(feats.norm(dim=1), torch.ones(1), atol=1e-5)


@pytest.mark.parametrize("unit", [False, True])
def test_lifted_readout_points_reads_the_2d_head_at_each_points_own_pixels(unit):
    """model.lifted_readout=points: psi(x) = normalize(trilinear(h)(x) + W_img c(x) + b_img) with the 2D head's
    map sampled at x's own projection (by hand here); at voxel centres it is the voxel volume itself."""
    from langocc.model.langocc_net import check_lifted_readout, query_volume

    grid = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(16, 16, 4))
    over = dict(encoder="voxel_sampling", image_head=True, unit_features=unit, head_hidden=16)
    net = LangOccNet(_cpu_like(lifted_image_head=True, lifted_readout="points", **over), grid).eval()
    vox = LangOccNet(_cpu_like(lifted_image_head=True, **over), grid).eval()
    plain = LangOccNet(_cpu_like(**over), grid).eval()
    vox.load_state_dict(net.state_dict())
    plain.load_state_dict(net.state_dict())
    K, T = _cams(2, 1, 64, 176)
    T[1, 0, :3, 3] = torch.tensor([0.5, -1.0, 1.4])  # the second sample's camera sits elsewhere
    images = torch.rand(2, 1, 3, 64, 176)
    with torch.no_grad():
        out, ref_vox, ref_h = net(images, K, T), vox(images, K, T), plain(images, K, T)
    assert out.point_readout is not None and ref_vox.point_readout is None
    assert torch.allclose(out.features, ref_vox.features)  # the volume (rendering) is the same either way
    centres = torch.from_numpy(voxel_centres(grid.bounds, grid.shape).reshape(-1, 3).astype("float32"))
    at_centres = net.query(centres[None].repeat(2, 1, 1), out)[1]  # (2, P, L)
    assert torch.allclose(at_centres, ref_vox.features.flatten(2).transpose(1, 2), atol=1e-4)

    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 2000, 3, generator=gen) * torch.tensor([13.5, 15.0, 3.0]) + torch.tensor([-6.0, -7.5, -0.9])
    got = net.query(pts, out)[1]
    h = query_volume(ref_h, pts, grid)[1]  # trilinear 3D-head features (the plain net's factored volume)
    for b in range(2):
        cam = (pts[b] - T[b, 0, :3, 3]) @ T[b, 0, :3, :3]
        uv = (cam @ K[b, 0].T)[:, :2] / cam[:, 2:]
        seen = (cam[:, 2] > 0.1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 175.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 63.5)
        g = torch.stack([(uv[:, 0] + 0.5) / 176 * 2 - 1, (uv[:, 1] + 0.5) / 64 * 2 - 1], -1)
        term = torch.nn.functional.grid_sample(out.image_features[b], g[None, None], padding_mode="border",
                                                 align_corners=False)[0, :, 0].T
        term = torch.where(seen[:, None], term, net.image_head.bias)  # unseen: the bias alone
        want = h[b] + term
        want = torch.nn.functional.normalize(want, dim=-1) if unit else want
        assert 50 < seen.sum() < 1950  # seen and unseen points both
        assert torch.allclose(got[b], want, atol=1e-4)
    assert not torch.allclose(got, vox.query(pts, ref_vox)[1], atol=1e-3)  # off the centres it reads other pixels
    for bad, match in [(dict(lifted_readout="nearest"), "'voxels' or 'points'"),
                       (dict(lifted_readout="points", **over), "lifted_image_head"),
                       (dict(lifted_readout="points", lifted_image_head=True, **{**over, "encoder": "lss"}),
                        "voxel_sampling")]:
        with pytest.raises(ValueError, match=match):
            check_lifted_readout(_cpu_like(**bad))
        with pytest.raises(ValueError, match=match):
            LangOccNet(_cpu_like(**bad), grid)


def test_classify_points_scores_prompts_at_the_points_with_the_points_readout():
    """classify_points: with the points readout the labels at voxel centres are the voxel volume's (same features
    there); the density does not depend on the readout."""
    from langocc.pipeline.evaluate import classify_points

    grid = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(16, 16, 4))
    over = dict(encoder="voxel_sampling", image_head=True, unit_features=True, head_hidden=16, lifted_image_head=True)
    torch.manual_seed(0)
    net = LangOccNet(_cpu_like(lifted_readout="points", **over), grid).eval()
    vox = LangOccNet(_cpu_like(**over), grid).eval()
    with torch.no_grad():
        net.image_head.bias.zero_()  # the random 2D head's bias would give every point the same best prompt
        net.image_head.weight.mul_(10.0)
    vox.load_state_dict(net.state_dict())
    K, T = _cams(1, 1, 64, 176)
    images = torch.rand(1, 1, 3, 64, 176)
    prompts = torch.randn(7, 24, generator=torch.Generator().manual_seed(1))
    plabel = np.arange(7) % 3
    centres = voxel_centres(grid.bounds, grid.shape).reshape(-1, 3).astype("float32")
    with torch.no_grad():
        lab_p, den_p = classify_points(net, net(images, K, T), centres, prompts, plabel, chunk=300)
        lab_v, den_v = classify_points(vox, vox(images, K, T), centres, prompts, plabel, chunk=300)
    assert np.array_equal(den_p, den_v)
    assert (lab_p == lab_v).mean() > 0.99  # equal up to near-ties of float rounding
    assert len(set(lab_p.tolist())) > 1
    pts = centres + 0.3  # off the centres: the prompt of the best cosine at each point's own features
    with torch.no_grad():
        out = net(images, K, T)
        lab, _ = classify_points(net, out, pts, prompts, plabel, chunk=300)
        f = net.query(torch.from_numpy(pts)[None], out)[1][0]
    want = plabel[(torch.nn.functional.normalize(f, dim=-1) @ torch.nn.functional.normalize(prompts, dim=-1).T).argmax(1)]
    assert (lab == want).mean() > 0.99


def test_a_points_readout_model_renders_its_features_at_the_samples_and_trains_through_them():
    from langocc.config import RenderConfig
    from langocc.rendering import render_outputs, render_sample_features

    grid = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(16, 16, 4))
    over = dict(encoder="voxel_sampling", image_head=True, unit_features=True, head_hidden=16, lifted_image_head=True)
    net = LangOccNet(_cpu_like(lifted_readout="points", **over), grid).train()
    K, T = _cams(1, 1, 64, 176)
    images = torch.rand(1, 1, 3, 64, 176)
    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=g) * torch.tensor([0.3, 1.0, 0.2])
                                      + torch.tensor([1.0, 0.0, -0.1]), dim=1)  # rays into the camera's view
    o = torch.tensor([[1.0, 0.0, 1.6]]).repeat(300, 1)
    render = RenderConfig(near=0.05, far=20.0, n_samples=32, stratified=False)
    out = net(images, K, T)
    res = render_outputs(out, [o], [d], grid, render)[0]
    want = render_sample_features(lambda p: out.point_readout.sample(0, p), res, o, d, grid, render.early_stop_eps)
    assert torch.allclose(res.features, want["features"]) and res.n_feature_samples == want["n_feature_samples"] > 0
    assert out.is_finite() and not out.formed  # neither the render nor the check formed the dense volume
    vox_out = VoxelOutputs(out.density, out.features)  # the same model read from its voxel volume
    assert out.formed and out.features.requires_grad  # formed on first read, under the forward's grad mode
    vox = render_outputs(vox_out, [o], [d], grid, render)[0]
    assert torch.allclose(res.opacity, vox.opacity) and not torch.allclose(res.features, vox.features, atol=1e-3)
    (res.features.pow(2).sum() + res.depth.sum()).backward()
    params = dict(net.named_parameters())
    for name in ("image_head.weight", "encoder.context.0.weight", "feature_head.net.0.weight"):
        assert params[name].grad.abs().sum() > 0, name
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in params.items() if n.startswith("density_head"))


def test_a_lifted_volume_read_after_the_forward_is_formed_as_inside_it_under_autocast():
    """The dense volume is formed lazily, but under the forward's autocast state: read outside an autocast forward,
    it equals the one read inside it (bf16 math), and differs from a plain fp32 forward's."""
    grid = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(8, 8, 2))
    over = dict(encoder="voxel_sampling", image_head=True, unit_features=True, head_hidden=16, lifted_image_head=True)
    net = LangOccNet(_cpu_like(**over), grid).eval()
    K, T = _cams(1, 1, 64, 176)
    images = torch.rand(1, 1, 3, 64, 176)
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            late = net(images, K, T)
            now = net(images, K, T)
            inside = now.features
        plain = net(images, K, T).features
    assert not late.formed
    assert torch.equal(late.features, inside) and not torch.equal(late.features.float(), plain.float())
