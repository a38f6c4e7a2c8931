"""data.num_input_frames: the encoder over the cameras of several keyframes, and their model input."""
import numpy as np
import pytest
import torch
from fixtures.model import ring_cameras

from langocc.config import GridConfig, ModelConfig
from langocc.model import LangOccNet
from langocc.pipeline.formats.model_input import frames_kwargs, input_keyframes, model_inputs

torch.set_num_threads(2)

GRID = GridConfig(bounds=(-8.0, -8.0, -1.0, 8.0, 8.0, 2.2), shape=(16, 16, 4))


def _model(**over) -> LangOccNet:
    m = dict(backbone="resnet18", pretrained=False, image_size=(64, 176), neck_channels=32,
             depth_bins=(1.0, 41.0, 2.0), lift_channels=8, decoder_channels=(8, 16, 32), decoder_out=32,
             head_hidden=16, head_layers=2, feature_dim=24)
    m.update(over)
    torch.manual_seed(0)
    return LangOccNet(ModelConfig(**m), GRID).eval()


def _cams(N, x=1.0):
    """:func:`ring_cameras` of the 64 x 176 test images, the ring's centre moved to (x, 0, 1.6)."""
    K, T = ring_cameras(N, 64, 176)
    T[..., 0, 3] = x
    return K, T


def test_a_keyframe_repeated_as_its_own_previous_one_changes_nothing():
    """The LSS volume is divided by F: the same cameras given twice (F = 2) give exactly the one-keyframe output,
    density and features; F must divide the cameras."""
    net = _model()
    K, T = _cams(3)
    images = torch.rand(1, 3, 3, 64, 176)
    pts = torch.rand(1, 500, 3) * torch.tensor([14.0, 14.0, 3.0]) + torch.tensor([-7.0, -7.0, -0.9])
    with torch.no_grad():
        one = net(images, K, T)
        two = net(images.repeat(1, 2, 1, 1, 1), K.repeat(1, 2, 1, 1), T.repeat(1, 2, 1, 1), **frames_kwargs(2))
        assert torch.allclose(one.density, two.density, atol=1e-5)
        assert torch.allclose(one.features, two.features, atol=1e-5)
        assert torch.allclose(net.query(pts, one)[1], net.query(pts, two)[1], atol=1e-5)
        with pytest.raises(ValueError, match="n_frames=4 must divide the 6 cameras"):
            net(images.repeat(1, 2, 1, 1, 1), K.repeat(1, 2, 1, 1), T.repeat(1, 2, 1, 1), n_frames=4)
    assert frames_kwargs(1) == {} and frames_kwargs(3) == {"n_frames": 3}


class _Cam:
    def __init__(self, i, T_world_ego):
        self.image = np.full((8, 16, 3), i, np.uint8)
        self.K = np.array([[10.0, 0, 7.5], [0, 10.0, 3.5], [0, 0, 1]])
        self.T_world_ego, self.T_ego_cam = T_world_ego, np.eye(4)


class _Keyframe:
    def __init__(self, i):
        T = np.eye(4)
        T[0, 3] = 2.0 * i  # the ego drives 2 m per keyframe along x
        self.T_world_ego_lidar, self.cameras = T, [_Cam(i, T), _Cam(i, T)]


def test_input_keyframes_clamp_at_the_scene_start_and_poses_are_in_the_current_ego_frame():
    kfs = [_Keyframe(i) for i in range(5)]
    assert [k.T_world_ego_lidar[0, 3] for k in input_keyframes(kfs, 3, 3)] == [6.0, 4.0, 2.0]
    assert [k.T_world_ego_lidar[0, 3] for k in input_keyframes(kfs, 1, 3)] == [2.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="num_input_frames must be >= 1"):
        input_keyframes(kfs, 1, 0)
    now, *previous = input_keyframes(kfs, 3, 2)
    images, K, T = model_inputs(now, (8, 16), previous)
    assert images.shape == (4, 8, 16, 3) and K.shape == (4, 3, 3)
    assert [int(i[0, 0, 0]) for i in images] == [3, 3, 2, 2]  # the current keyframe's cameras first
    np.testing.assert_allclose(T[:, 0, 3], [0.0, 0.0, -2.0, -2.0])  # t-1's cameras 2 m behind ego(t)


def test_concat_fusion_stacks_the_current_volume_and_the_previous_one_without_gradient():
    """model.temporal_fusion concat (BEVDet4D's): the volume is [V_t | V_{t-1}] with 2C channels, each half the
    keyframe's cameras pooled alone; no gradient reaches the previous keyframe's images; with one input keyframe
    the second half repeats the first; the decoder takes 2C channels."""
    net = _model(temporal_fusion="concat")
    enc, C = net.encoder, 8
    assert enc.out_channels == 2 * C
    assert next(p for p in net.decoder.parameters() if p.ndim == 5).shape[1] == 2 * C
    K, T = _cams(3)
    K2, T2 = torch.cat([K, K], dim=1), torch.cat([T, _cams(3, x=-1.0)[1]], dim=1)
    g = torch.Generator().manual_seed(1)
    images = torch.rand(1, 6, 3, 64, 176, generator=g)
    with torch.no_grad():
        both = enc(images, K2, T2, n_frames=2)
        now = enc(images[:, :3], K, T)
        before = enc(images[:, 3:], K2[:, 3:], T2[:, 3:])
    assert both.shape[1] == 2 * C
    assert torch.allclose(both[:, :C], now[:, :C], atol=1e-6) and torch.allclose(both[:, C:], before[:, :C], atol=1e-6)
    assert torch.equal(now[:, :C], now[:, C:])
    x = images.clone().requires_grad_(True)
    net.train()(x, K2, T2, n_frames=2).density.mean().backward()
    assert x.grad[:, :3].abs().sum() > 0 and x.grad[:, 3:].abs().sum() == 0
    with pytest.raises(ValueError, match="model.temporal_fusion must be one of mean, concat"):
        _model(temporal_fusion="sum")
    from langocc.config import load_config

    assert load_config("paper").model.temporal_fusion == "concat" and load_config("cpu").model.temporal_fusion == "mean"


@pytest.mark.parametrize("fusion", ["concat", "mean"])
def test_with_concat_each_keyframe_is_its_own_batch_norm_batch_in_training(fusion):
    """BEVDet4D runs each keyframe's backbone, neck and depth net as a batch of its own (the earlier ones under
    no_grad): in training mode the current keyframe's half of the volume does not depend on the earlier keyframe's
    images, and equals that keyframe lifted alone; the batch-norm running statistics see each keyframe's batch. With
    mean fusion the keyframes share one batch (the earlier images move the current half through the statistics)."""
    net = _model(temporal_fusion=fusion).train()
    enc, C = net.encoder, 8
    K, T = _cams(3)
    K2, T2 = torch.cat([K, K], dim=1), torch.cat([T, _cams(3, x=-1.0)[1]], dim=1)
    g = torch.Generator().manual_seed(2)
    images = torch.rand(1, 6, 3, 64, 176, generator=g)
    other = images.clone()
    other[:, 3:] = torch.rand(1, 3, 3, 64, 176, generator=g)
    a = enc(images, K2, T2, n_frames=2)
    b = enc(other, K2, T2, n_frames=2)
    if fusion == "mean":
        alone = (enc(images[:, :3], K, T) + enc(images[:, 3:], K2[:, 3:], T2[:, 3:])) / 2  # separate batches
        assert not torch.allclose(a, alone, atol=1e-4) and not torch.allclose(a, b, atol=1e-4)
        return
    assert torch.allclose(a[:, :C], b[:, :C], atol=1e-6) and not torch.allclose(a[:, C:], b[:, C:], atol=1e-3)
    assert torch.allclose(a[:, :C], enc(images[:, :3], K, T)[:, :C], atol=1e-6)
    bn = next(m for m in enc.neck.modules() if isinstance(m, torch.nn.BatchNorm2d))
    seen = []
    hook = bn.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    enc(images, K2, T2, n_frames=2)
    hook.remove()
    assert seen == [3, 3]  # the earlier keyframe's 3 cameras, then the current one's


def test_the_stereo_reference_keyframe_gives_its_cost_and_is_not_lifted():
    """model.stereo_reference_frame (BEVStereo4D's extra reference): with 3 input keyframes the volume is that of
    t and t-1 (concat: [V_t | V_{t-1}]), V_{t-1} with its stereo cost against t-2, so t-2's images change the
    second half only; the paper preset reads 3 keyframes; a config without stereo or with fewer keyframes is
    refused."""
    from langocc.config import load_config
    from langocc.errors import ConfigError

    over = dict(temporal_fusion="concat", temporal_stereo=True, stereo_cost="authors", stereo_reference_frame=True,
                feature_stride=16)
    net = _model(**over)
    plain = _model(**{**over, "stereo_reference_frame": False})
    C = 8
    K, T = _cams(3)
    K3 = torch.cat([K, K, K], dim=1)
    T3 = torch.cat([T, _cams(3, x=-1.0)[1], _cams(3, x=-3.0)[1]], dim=1)
    g = torch.Generator().manual_seed(2)
    images = torch.rand(1, 9, 3, 64, 176, generator=g)
    other = images.clone()
    other[:, 6:] = torch.rand(1, 3, 3, 64, 176, generator=g)  # another t-2
    with torch.no_grad():
        vol = net.encoder(images, K3, T3, n_frames=3)
        vol_other = net.encoder(other, K3, T3, n_frames=3)
        two = plain.encoder(images[:, :6], K3[:, :6], T3[:, :6], n_frames=2)
    assert vol.shape[1] == 2 * C
    assert torch.allclose(vol[:, :C], vol_other[:, :C], atol=1e-6)  # V_t: its cost is against t-1
    assert not torch.allclose(vol[:, C:], vol_other[:, C:], atol=1e-4)  # V_{t-1}: its cost reads t-2
    assert torch.allclose(vol[:, :C], two[:, :C], atol=1e-6)
    paper = load_config("paper")
    assert paper.data.num_input_frames == 3 and paper.model.stereo_reference_frame
    with pytest.raises(ConfigError, match="stereo_reference_frame"):
        load_config("tiny", {"model": {"stereo_reference_frame": True, "temporal_stereo": True},
                             "data": {"num_input_frames": 2}})
