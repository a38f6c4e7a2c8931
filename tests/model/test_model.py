"""LangOccNet: output shapes for paper and CPU-like configs, any grid / image size / feature dim, query()."""
import logging

import pytest
import torch

from langocc.config import ExperimentConfig, GridConfig, ModelConfig, load_config
from langocc.geometry import scale_intrinsics
from langocc.model import LangOccNet, VoxelOutputs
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
    assert net.encoder.n_depth == 88 and net.encoder.lift_channels == 32
    assert net.encoder.out_channels == 64  # temporal_fusion concat: [V_t | V_{t-1}]
    assert net.feature_dim == 512 and tuple(net.grid.shape) == (200, 200, 16)
    assert sum(isinstance(m, torch.nn.Linear) for m in net.density_head.modules()) == 4  # 3 hidden x 256 + out
    with torch.no_grad():  # neck output at stride 16 for the 256x704 input: 16 x 44 cells
        feat = net.encoder.neck(net.encoder.backbone(torch.rand(1, 3, 256, 704)))
    assert feat.shape == (1, 256, 16, 44)


@pytest.mark.parametrize("stride", [4, 8, 16, 32])
def test_feature_stride_sets_the_context_map_size_and_only_its_levels_have_weights(stride):
    cfg = load_config("tiny", {"model": {"feature_stride": stride, "image_size": [64, 128]}})
    net = LangOccNet(cfg).eval()
    H, W = cfg.model.image_size
    with torch.no_grad():
        depth, ctx = net.encoder.depth_and_context(torch.rand(1, 2, 3, H, W))
    assert ctx.shape == (1, 2, cfg.model.lift_channels, H // stride, W // stride)
    assert depth.shape == (1, 2, net.encoder.n_depth, H // stride, W // stride)
    # the neck fuses the backbone levels from the stride up: a stride-8 model has the laterals of 8, 16 and 32 only,
    # so its parameters (and its checkpoints) are those of a backbone without the stride-4 level
    assert len(net.encoder.neck.lateral) == len([s for s in (4, 8, 16, 32) if s >= stride])
    with pytest.raises(ValueError, match="feature_stride 2"):
        LangOccNet(load_config("tiny", {"model": {"feature_stride": 2}}))


@pytest.mark.slow
def test_paper_config_forward_shapes():
    """The paper preset on 2 keyframes of 2 cameras at 256 x 704 (the previous one 2 m behind): the authors'
    temporal stereo, and the same network read with the current keyframe alone."""
    from langocc.model.stereo_authors import BEVStereoDepth

    net = LangOccNet(load_config("paper")).eval()
    assert isinstance(net.encoder.stereo, BEVStereoDepth)
    K, T = _cams(1, 2, 256, 704)
    T_prev = T.clone()
    T_prev[..., 0, 3] -= 2.0
    images = torch.rand(1, 4, 3, 256, 704)
    with torch.no_grad():
        out = net(images, torch.cat([K, K], 1), torch.cat([T, T_prev], 1), n_frames=2)
        alone = net(images[:, :2], K, T)
    for o in (out, alone):
        assert o.density.shape == (1, 200, 200, 16) and o.features.shape == (1, 512, 200, 200, 16)
        assert torch.isfinite(o.density).all()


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
        net.encoder.forward = lambda images, K, T, n_frames=1, return_depth=False, c=net.encoder.out_channels: (
            torch.ones(1, c, 48, 48, 8), None)
        with torch.no_grad():
            d = net(torch.zeros(1, 1, 3, 64, 176), K, T).density[0, 18:30, 18:30, 4]
        spread[on] = float(d.max() - d.min())
    assert spread[False] < 1e-6 and spread[True] > 1e-5


def test_lift_norm_puts_the_lifted_volume_on_the_scale_of_the_positions():
    grid = GridConfig(bounds=(-24.0, -24.0, -1.0, 24.0, 24.0, 2.2), shape=(48, 48, 8))
    K, T = _cams(1, 1, 64, 176)
    seen = {}
    for on in (False, True):
        torch.manual_seed(0)
        net = LangOccNet(_cpu_like(position_channels=True, lift_norm=on, decoder_channels=(8, 16)), grid).train()
        assert (net.lift_norm is not None) == on
        first = next(p for p in net.decoder.parameters() if p.ndim == 5)
        assert first.shape[1] == net.encoder.out_channels + 3  # the norm keeps the channels
        captured = {}
        net.decoder.register_forward_pre_hook(lambda m, args: captured.setdefault("x", args[0].detach()))
        net(torch.rand(1, 1, 3, 64, 176), K, T)
        lifted, pos = captured["x"][0, :-3], captured["x"][0, -3:]
        seen[on] = float(lifted.std() / pos.std())
    assert seen[False] < 0.3  # sum-pooled p_k c: far below the coordinates' scale
    assert 1.0 < seen[True] < 2.5  # unit variance per channel in training mode against the coordinates' 0.58


def test_head_activation_is_relu_by_default_softplus_selectable_and_old_checkpoints_keep_softplus():
    from langocc.config import config_from_dict, config_to_dict, load_config
    from langocc.model.heads import MLP

    assert isinstance(MLP(4, 8, 2, 3).net[1], torch.nn.ReLU)
    assert isinstance(MLP(4, 8, 2, 3, activation="softplus").net[1], torch.nn.Softplus)
    with pytest.raises(ValueError, match="head activation"):
        MLP(4, 8, 2, 3, activation="gelu")
    data = config_to_dict(load_config("tiny"))
    assert data["model"]["head_activation"] == "relu"
    data["model"].pop("head_activation")  # a checkpoint written before the field existed was built with Softplus
    assert config_from_dict(data).model.head_activation == "softplus"


def test_normalize_factored_equals_f_normalize_of_the_dense_features():
    from langocc.model.langocc_net import normalize_factored

    g = torch.Generator().manual_seed(0)
    proj = torch.nn.Linear(6, 10)
    z = torch.randn(2, 3, 4, 5, 6, generator=g)
    basis = torch.cat([z, torch.ones(2, 3, 4, 5, 1)], dim=-1)
    nb = normalize_factored(basis, proj)
    psi = proj(z)
    got = torch.nn.functional.linear(nb[..., :-1], proj.weight) + nb[..., -1:] * proj.bias
    assert torch.allclose(got, torch.nn.functional.normalize(psi, dim=-1), atol=1e-5)
