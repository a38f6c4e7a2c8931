"""model.depth_net camera_aware: BEVDepth's camera-aware depth net (langocc.model.depth_net), the camera parameters
it reads, and the augmentation affines the trainer hands it."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fixtures.stereo import moving_rig, stereo_tiny
from langocc.config import load_config
from langocc.model import LangOccNet
from langocc.model.depth_net import (ASPP, CameraAwareDepthNet, DeformableConv, camera_parameters,
                                     camera_parameters_of_inputs)
from langocc.model.stereo_authors import BEVStereoDepth

torch.set_num_threads(2)


def _pose(x, y, z, yaw_deg=0.0):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    T[:3, 3] = torch.tensor([x, y, z], dtype=torch.float64)
    return T


def test_the_camera_parameters_are_bevdets_27_numbers_in_its_order():
    K = torch.tensor([[500.0, 0, 300], [0, 510, 150], [0, 0, 1]], dtype=torch.float64)
    A = torch.tensor([[0.9, 0.1, -12.0], [-0.1, 0.9, -30.0], [0, 0, 1]], dtype=torch.float64)
    F_bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    T = _pose(1.5, -0.5, 1.6, 30.0)
    m = camera_parameters(K, A, F_bda, T)
    assert m.shape == (27,)
    assert m[:4].tolist() == [500, 510, 300, 150]
    assert m[4:10].tolist() == pytest.approx([0.9, 0.1, -12, -0.1, 0.9, -30])
    assert m[10:15].tolist() == [-1, 0, 0, 1, 1]
    assert torch.equal(m[15:], T[:3].reshape(12))
    assert camera_parameters(K[None, None], A[None, None], F_bda[None], T.expand(2, 3, 4, 4)).shape == (2, 3, 27)


def test_the_parameters_of_the_inputs_undo_the_augmentation_and_give_earlier_keyframes_the_current_poses():
    """K_net = A K and T_net = diag(F, 1) T: the parameters hold K, A, F and T; a camera of the previous keyframe
    takes the pose of the same camera of the current one (BEVStereo4D's sensor2keyegos[0])."""
    K = torch.tensor([[400.0, 0, 220], [0, 400, 120], [0, 0, 1]], dtype=torch.float64)
    A = torch.tensor([[1.05, 0.02, -4.0], [-0.02, 1.05, -9.0], [0, 0, 1]], dtype=torch.float64)
    F_bda = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))
    T_now, T_prev = _pose(1.0, 0.0, 1.6, 10.0), _pose(-1.0, 0.2, 1.6, 12.0)
    flip = torch.eye(4, dtype=torch.float64)
    flip[:3, :3] = F_bda
    K_net = (A @ K).expand(1, 2, 3, 3)
    T_net = torch.stack([flip @ T_now, flip @ T_prev])[None]
    m = camera_parameters_of_inputs(K_net, T_net, 2, A.expand(1, 2, 3, 3), F_bda[None])
    expected = camera_parameters(K, A, F_bda, T_now)
    assert torch.allclose(m[0, 0], expected, atol=1e-9) and torch.allclose(m[0, 1], expected, atol=1e-9)
    plain = camera_parameters_of_inputs(K_net, T_net, 1)  # no augmentation given: the identity
    assert torch.allclose(plain[0, 1], camera_parameters(A @ K, torch.eye(3, dtype=torch.float64),
                                                          torch.eye(3, dtype=torch.float64), flip @ T_prev))


def test_the_deformable_conv_starts_as_the_plain_grouped_conv_and_learns_offsets():
    g = torch.Generator().manual_seed(0)
    layer = DeformableConv(8, groups=4)
    x = torch.randn(2, 8, 9, 11, generator=g, requires_grad=True)
    y = layer(x)
    assert torch.allclose(y, F.conv2d(x, layer.conv.weight, padding=1, groups=4), atol=1e-5)
    y.square().sum().backward()
    assert layer.conv_offset.weight.grad.abs().sum() > 0


def test_aspp_keeps_the_channels_and_sees_the_whole_map():
    """Output channels = input channels; the pooled branch makes every output cell depend on a far-away input cell
    (beyond the largest dilation's reach)."""
    torch.manual_seed(0)
    aspp = ASPP(8, 4).eval()
    x = torch.randn(1, 8, 16, 60)
    y = aspp(x)
    assert y.shape == x.shape
    x2 = x.clone()
    x2[..., -1] += 5.0  # the last column: 59 cells from the first, beyond dilation 18's reach of 18
    assert not torch.allclose(aspp(x2)[..., 0], y[..., 0])


def test_the_net_gates_both_branches_with_the_camera_and_every_layer_learns():
    torch.manual_seed(0)
    net = CameraAwareDepthNet(16, 16, 6, 10, aspp_channels=4, dcn=True)
    x = torch.randn(3, 16, 8, 10)
    m = torch.randn(3, 27)
    logits, context = net.train()(x, m)
    assert logits.shape == (3, 10, 8, 10) and context.shape == (3, 6, 8, 10)
    (logits.square().mean() + context.square().mean()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    net.eval()
    with torch.no_grad():
        a, c = net(x, m)
        m2 = m.clone()
        m2[:, 0] += 3.0  # another focal length
        b, d = net(x, m2)
    assert not torch.allclose(a, b) and not torch.allclose(c, d)


def _camera_aware_tiny(stereo: bool):
    cfg = load_config("tiny", {"model": {"depth_net": "camera_aware", "depth_aspp_channels": 4,
                                         "temporal_stereo": stereo, "stereo_cost": "authors"},
                               "data": {"num_input_frames": 2 if stereo else 1}})
    cfg.model.feature_dim = 16
    torch.manual_seed(0)
    return cfg, LangOccNet(cfg)


@pytest.mark.parametrize("stereo", [False, True], ids=["mono", "authors-stereo"])
def test_the_network_reads_the_augmentation_through_the_camera_parameters(stereo):
    """The lifted depth changes with the IDA affine and the BEV flip handed to forward (with the same K and poses),
    and with BEVStereo's cost the ASPP sits in the stereo branch before the logit conv."""
    cfg, net = _camera_aware_tiny(stereo)
    F_ = 2 if stereo else 1
    K, T = moving_rig(F_)
    enc = net.encoder
    if stereo:
        assert isinstance(enc.stereo, BEVStereoDepth) and enc.depth_net.depth_conv is None
        assert isinstance(enc.stereo.depth_conv[-2], ASPP)
    else:
        assert isinstance(enc.depth_net.depth_conv[-2], ASPP)
    images = torch.rand(1, 6 * F_, 3, 64, 112, generator=torch.Generator().manual_seed(1))
    out = net.train()(images, K, T, n_frames=F_)
    (out.density.mean() + out.basis.square().mean()).backward()
    for name in ("depth_mlp.0.weight", "context_mlp.0.weight", "depth_se.conv_expand.weight", "bn.weight"):
        assert enc.depth_net.get_parameter(name).grad.abs().sum() > 0, name
    net.eval()
    ida = torch.eye(3).repeat(1, 6 * F_, 1, 1)
    ida[..., 0, 0] = ida[..., 1, 1] = 1.1
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))[None]
    with torch.no_grad():
        plain = net(images, K, T, n_frames=F_).depth_prob
        again = net(images, K, T, n_frames=F_, ida=torch.eye(3).repeat(1, 6 * F_, 1, 1), bda=torch.eye(3)[None])
        scaled = net(images, K, T, n_frames=F_, ida=ida).depth_prob
        flipped = net(images, K, T, n_frames=F_, bda=bda).depth_prob
    assert torch.allclose(plain, again.depth_prob, atol=1e-6)  # None is the identity
    assert not torch.allclose(plain, scaled, atol=1e-5) and not torch.allclose(plain, flipped, atol=1e-5)


def test_the_paper_preset_uses_the_authors_depth_net():
    m = load_config("paper").model
    assert (m.depth_net, m.depth_aspp_channels, m.depth_dcn) == ("camera_aware", 96, False)
    assert load_config("cpu").model.depth_net == "plain"


def test_an_unknown_depth_net_is_refused():
    cfg, _ = stereo_tiny("authors", stereo=False)
    cfg.model.depth_net = "bevdepth"
    with pytest.raises(ValueError, match="model.depth_net must be one of plain, camera_aware"):
        LangOccNet(cfg)


def test_mono_and_stereo_start_from_the_same_weights_outside_their_depth_layers():
    """A mono vs stereo ablation with the camera-aware net starts both runs from the same weights: every layer but
    the mono depth conv and the stereo branch is equal at the same seed."""
    _, mono = _camera_aware_tiny(False)
    _, stereo = _camera_aware_tiny(True)
    a, b = mono.state_dict(), stereo.state_dict()
    own = lambda k: k.startswith("encoder.depth_net.depth_conv.") or k.startswith("encoder.stereo.")  # noqa: E731
    shared = [k for k in a if not own(k)]
    assert shared and set(shared) == {k for k in b if not own(k)}
    for k in shared:
        assert torch.equal(a[k], b[k]), k


def test_the_camera_parameters_stay_float32_under_autocast():
    K = torch.tensor([[[[400.0, 0, 220], [0, 400, 120], [0, 0, 1]]]])
    T = _pose(1.0, 2.0, 1.6, 20.0).float()[None, None]
    ref = camera_parameters_of_inputs(K, T, 1)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        m = camera_parameters_of_inputs(K, T, 1, torch.eye(3)[None, None] * 1.0, torch.eye(3)[None])
    assert m.dtype == torch.float32 and torch.equal(m, ref)
