"""Voxel-sampling lifting: projected voxel centres sample the camera features, averaged over the cameras."""
import numpy as np
import torch

from langocc.config import GridConfig, load_config
from langocc.model import LangOccNet
from langocc.geometry import voxel_centres
from langocc.model.voxel_sampling import project_to_cameras, sample_camera_features

GRID = GridConfig(bounds=(-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), shape=(8, 8, 2))


def _forward_camera():
    """A camera at the ego origin looking along +x (camera z = ego x, camera x = -ego y, camera y = -ego z)."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    K = torch.tensor([[20.0, 0.0, 15.5], [0.0, 20.0, 11.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K, T


def test_voxel_centres_are_the_grid_centres_in_flat_order():
    c = torch.from_numpy(voxel_centres(GRID.bounds, GRID.shape).reshape(-1, 3)).float()
    assert c.shape == (8 * 8 * 2, 3)
    assert torch.allclose(c[0], torch.tensor([-3.5, -3.5, -0.5]))
    assert torch.allclose(c[1], torch.tensor([-3.5, -3.5, 0.5]))  # z fastest, as the volume's flat index
    assert torch.allclose(c[-1], torch.tensor([3.5, 3.5, 0.5]))


def test_sampling_reads_the_feature_at_the_projection_and_counts_cameras():
    K, T = _forward_camera()
    H, W = 24, 32
    pts = torch.tensor([[4.0, 0.5, -0.25], [2.0, -1.0, 0.3], [-3.0, 0.0, 0.0]], dtype=torch.float64)
    uv, valid = project_to_cameras(pts, K[None, None], T[None, None], (H, W))
    # independent projection: u = fx (-y) / x + cx, v = fy (-z) / x + cy
    expect = torch.stack([20 * -pts[:, 1] / pts[:, 0] + 15.5, 20 * -pts[:, 2] / pts[:, 0] + 11.5], 1)
    assert torch.allclose(uv[0, 0, :2], expect[:2])
    assert valid[0, 0].tolist() == [True, True, False]  # the last point is behind the camera
    # a full-resolution map whose two channels are u and v: bilinear sampling of a linear ramp is exact
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    feat = torch.stack([uu, vv])[None, None]  # (1, 1, 2, H, W)
    out = sample_camera_features(feat, uv, valid, (H, W))
    assert out.shape == (1, 3, 3)
    assert torch.allclose(out[0, :2, :2].T, expect[:2], atol=1e-9)
    assert out[0, 2].tolist() == [1.0, 1.0, 0.0]  # camera count
    assert torch.all(out[0, :2, 2] == 0)  # unseen voxel: zero feature
    # two identical cameras: the mean is unchanged, the count doubles
    out2 = sample_camera_features(feat.expand(1, 2, 2, H, W), uv.expand(1, 2, 3, 2), valid.expand(1, 2, 3), (H, W))
    assert torch.allclose(out2[0, :2], out[0, :2]) and out2[0, 2].tolist() == [2.0, 2.0, 0.0]


def test_voxel_sampling_encoder_in_the_network_depends_on_the_image_at_the_seen_voxels():
    cfg = load_config("tiny", {"model": {"encoder": "voxel_sampling"}})
    torch.manual_seed(0)
    net = LangOccNet(cfg).eval()
    B, N = 1, 2
    Hs, Ws = cfg.model.image_size
    K = torch.tensor([[Ws / 2, 0, Ws / 2 - 0.5], [0, Ws / 2, Hs / 2 - 0.5], [0, 0, 1.0]]).expand(B, N, 3, 3)
    Kf, Tf = _forward_camera()
    T = Tf.float().expand(B, N, 4, 4).clone()
    T[0, 1, :3, :3] = -T[0, 1, :3, :3] @ torch.diag(torch.tensor([1.0, -1.0, 1.0]))  # second camera looks along -x
    img = torch.rand(B, N, 3, Hs, Ws, generator=torch.Generator().manual_seed(1))
    vol = net.encoder(img, K, T)
    assert vol.shape == (B, net.encoder.out_channels, *cfg.grid.shape)
    vol2 = net.encoder(img.flip(-1), K, T)
    assert not torch.allclose(vol, vol2)
    out = net(img, K, T)
    assert out.density.shape == (B, *cfg.grid.shape) and np.isfinite(out.density.detach().numpy()).all()
