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
