"""model.temporal_stereo with ``model.stereo_cost: authors``: BEVStereo's cost (SAD of the stride-4 maps, softmax
over the bins, no gradient) fed to the depth net (langocc.model.stereo_authors)."""
import pytest
import torch
import torch.nn.functional as F

from fixtures.stereo import DEPTHS, H, K, W, h, w, moving_rig, plane_texture, pose, stereo_tiny
from langocc.config import load_config
from langocc.model import LangOccNet
from langocc.model.lifting import depth_bin_centres, frustum_points
from langocc.model.stereo import project_to_camera
from langocc.model.stereo_authors import INVALID_BIAS, BEVStereoDepth, sad_cost_probabilities

torch.set_num_threads(2)


def _one(x):
    return x[None, None]


@pytest.mark.parametrize("cells", ["centres", "corners"])
@pytest.mark.parametrize("motion", [(0.0, 1.5, 0.0), (-1.0, 1.5, 0.0), (-1.5, -1.5, 3.0), (0.0, -2.0, -2.0)],
                         ids=["sideways", "forward+sideways", "forward+sideways+yaw", "sideways+yaw"])
def test_the_sad_cost_peaks_at_the_true_depth_of_a_textured_plane(motion, cells):
    """The plane of the correlation test (z-depth 5 m, bin 4), seen from a previous pose 1.5 - 2 m to the side:
    where the neighbouring bins sample the previous image at least half a cell away from the true bin, the stereo
    probability q peaks at the true bin in >= 95 % of the cells, and its mean over the cells peaks there; with the
    cells at the pixel centres and with BEVDet's corner-to-corner cells (``model.frustum_cells``)."""
    dx, dy, yaw = motion
    depth, k_true = 5.0, 4
    T_now, T_prev = pose(0.0, 0.0), pose(dx, dy, yaw)
    now = plane_texture(T_now, depth, cells=cells)
    prev = plane_texture(T_prev, depth, cells=cells)
    points = frustum_points(_one(K), _one(T_now), (H, W), (h, w), DEPTHS, cells)
    q = sad_cost_probabilities(_one(now), _one(prev), points, _one(K), _one(T_prev), (H, W), cells=cells)
    assert q.shape == (1, 1, len(DEPTHS), h, w) and torch.allclose(q.sum(dim=2), torch.ones(()), atol=1e-5)
    grid, valid = project_to_camera(points, _one(K), _one(T_prev), (H, W), cells)
    grid, valid, q = grid[0, 0], valid[0, 0], q[0, 0]
    at = (grid + 1) / 2 * (torch.tensor([w, h]) - (1 if cells == "corners" else 0))  # in cells
    apart = torch.minimum((at[k_true] - at[k_true - 1]).norm(dim=-1), (at[k_true] - at[k_true + 1]).norm(dim=-1))
    resolvable = valid[k_true] & valid[k_true - 1] & valid[k_true + 1] & (apart >= 0.5)
    assert resolvable.float().mean() > 0.5
    hit = (q.argmax(dim=0) == k_true)[resolvable].float().mean().item()
    assert hit >= 0.95, f"q peaks at the true bin in {hit:.1%} of the resolvable cells"
    profile = torch.stack([q[k][valid[k_true]].mean() for k in range(len(DEPTHS))])
    assert profile.argmax() == k_true


def test_the_cost_is_the_sad_over_all_channels_plus_the_bias_where_unseen_without_gradient():
    """Random features (10 channels: groups of 4, 4 and 2), a previous camera 6 m ahead and 3 m to the left (many
    bins behind it or outside its image): q equals softmax(-(sum_c |f_c - s_c| + 5 [unseen])) computed in one
    piece from an independent projection (on the cells none of whose bins lies on the image border itself); it
    carries no gradient and does not depend on the group size."""
    T_now, T_prev = pose(0.0, 0.0), pose(6.0, 3.0)
    g = torch.Generator().manual_seed(1)
    now = torch.randn(1, 1, 10, h, w, generator=g, requires_grad=True)
    prev = torch.randn(1, 1, 10, h, w, generator=g, requires_grad=True)
    points = frustum_points(_one(K), _one(T_now), (H, W), (h, w), DEPTHS)
    q = sad_cost_probabilities(now, prev, points, _one(K), _one(T_prev), (H, W))
    assert not q.requires_grad
    x_cam = (points[0, 0] - T_prev[:3, 3]) @ T_prev[:3, :3]  # (D, h, w, 3) in the previous camera
    z = x_cam[..., 2]
    uv = (x_cam @ K.T)[..., :2] / z[..., None].clamp_min(1e-6)
    seen = (z > 1e-3) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
    assert seen.any() and (~seen).any()
    gxy = torch.stack([2 * (uv[..., 0] + 0.5) / W - 1, 2 * (uv[..., 1] + 0.5) / H - 1], dim=-1)
    s = F.grid_sample(prev.detach()[0], gxy.reshape(1, -1, w, 2), align_corners=False, padding_mode="border")
    s = s.view(10, len(DEPTHS), h, w) * seen
    cost = (now.detach()[0, 0, :, None] - s).abs().sum(dim=0) + INVALID_BIAS * (~seen).float()
    valid = project_to_camera(points, _one(K), _one(T_prev), (H, W))[1][0, 0]
    agree = (seen == valid).all(dim=0)  # cells with no bin on the image border itself (float rounding decides there)
    assert agree.float().mean() > 0.9
    assert torch.allclose(q[0, 0][:, agree], (-cost).softmax(dim=0)[:, agree], atol=1e-5)
    assert torch.allclose(q, sad_cost_probabilities(now, prev, points, _one(K), _one(T_prev), (H, W), group=3))


def test_zero_motion_gives_a_flat_cost_where_every_bin_is_seen():
    """A keyframe matched with itself: every bin samples the cell itself, the SAD is 0 and q is uniform (1 / D)."""
    feats = torch.randn(1, 1, 8, h, w, generator=torch.Generator().manual_seed(2))
    T = pose(0.0, 0.0)
    points = frustum_points(_one(K), _one(T), (H, W), (h, w), DEPTHS)
    q = sad_cost_probabilities(feats, feats, points, _one(K), _one(T), (H, W))
    assert torch.allclose(q, torch.full_like(q, 1.0 / len(DEPTHS)), atol=1e-6)


def _authors_tiny(stereo: bool = True):
    return stereo_tiny("authors", stereo=stereo)


def test_the_paper_preset_uses_the_authors_stereo_and_the_tiny_net_trains_every_stereo_layer():
    assert load_config("paper").model.stereo_cost == "authors"
    cfg, net = _authors_tiny()
    enc = net.encoder
    assert isinstance(enc.stereo, BEVStereoDepth) and len(enc.stereo.cost_net) == 4  # stride 16: two stages
    assert enc.depth_net[3].out_channels == cfg.model.lift_channels  # the 1x1 conv gives the context only
    K2, T2 = moving_rig(2)
    images = torch.rand(1, 12, 3, 64, 112, generator=torch.Generator().manual_seed(3))
    out = net.train()(images, K2, T2, n_frames=2)
    (out.density.mean() + out.basis.square().mean()).backward()
    for name, p in net.named_parameters():
        if name.startswith("encoder.stereo.") or name.startswith("encoder.depth_net."):
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    with torch.no_grad():  # read with one input keyframe: a zero cost volume, finite output
        one = net.eval()(images[:, :6], K2[:, :6], T2[:, :6])
    assert one.is_finite()


def test_the_depth_of_the_current_keyframe_depends_on_the_previous_images_and_the_oldest_does_not():
    cfg, net = _authors_tiny()
    net.eval()
    K2, T2 = moving_rig(2)
    g = torch.Generator().manual_seed(4)
    images = torch.rand(1, 12, 3, 64, 112, generator=g)
    other = images.clone()
    other[:, 6:] = torch.rand(1, 6, 3, 64, 112, generator=g)  # another previous keyframe
    from langocc.model.langocc_net import resize_inputs

    with torch.no_grad():
        img, Kr = resize_inputs(images, K2, tuple(cfg.model.image_size))
        img_o, _ = resize_inputs(other, K2, tuple(cfg.model.image_size))
        d, _ = net.encoder.depth_and_context(img, Kr, T2, n_frames=2)
        d_o, _ = net.encoder.depth_and_context(img_o, Kr, T2, n_frames=2)
        d_alone, _ = net.encoder.depth_and_context(img[:, :6], Kr[:, :6], T2[:, :6], n_frames=1)
        d_prev_alone, _ = net.encoder.depth_and_context(img_o[:, 6:], Kr[:, 6:], T2[:, 6:], n_frames=1)
    assert torch.allclose(d.sum(dim=2), torch.ones(()), atol=1e-5)
    assert not torch.allclose(d[:, :6], d_o[:, :6], atol=1e-4)  # the cost reads the previous images
    assert not torch.allclose(d[:, :6], d_alone, atol=1e-4)  # and differs from a zero cost
    assert torch.allclose(d_o[:, 6:], d_prev_alone, atol=1e-5)  # the oldest keyframe: a zero cost, as alone


def test_the_authors_stereo_leaves_the_initial_weights_of_the_other_layers_unchanged():
    """The same seed gives the mono network's weights everywhere but the stereo branch; the 1x1 conv keeps the mono
    conv's context rows (a mono vs stereo ablation starts both runs from the same weights)."""
    cfg, net = _authors_tiny()
    _, mono = _authors_tiny(stereo=False)
    ours, ref = net.state_dict(), mono.state_dict()
    D = net.encoder.n_depth
    for k, v in ref.items():
        if k.startswith("encoder.depth_net.3."):
            assert torch.equal(ours[k], v[D:]), k
        else:
            assert torch.equal(ours[k], v), k
    assert {k for k in ours if k not in ref} == {k for k in ours if k.startswith("encoder.stereo.")}


def test_the_stereo_branch_at_the_paper_shapes():
    """6 cameras x 2 keyframes at 256 x 704: stride-4 maps of 64 x 176 cells (16 of ResNet-50's 256 channels, to
    keep the test short), 88 bins, the lifting at stride 16 (16 x 44), 256 hidden channels: forward and backward;
    the gradient reaches the hidden features, not the stereo features (the cost is computed without gradient)."""
    from fixtures.model import ring_cameras

    K6, T6 = ring_cameras(6, 256, 704)
    T_prev = T6.clone()
    T_prev[..., 0, 3] -= 2.0
    Ks, Ts = K6.repeat(1, 2, 1, 1), torch.cat([T6, T_prev], dim=1)
    depths = depth_bin_centres((1.0, 45.0, 0.5))
    torch.manual_seed(0)
    branch = BEVStereoDepth(256, 88, 16)
    hidden = torch.rand(12, 256, 16, 44, requires_grad=True)
    stereo = torch.rand(12, 16, 64, 176, requires_grad=True)
    points = frustum_points(Ks[:, :6], Ts[:, :6], (256, 704), (64, 176), depths)
    logits = branch(hidden, stereo, points, Ks, Ts, (256, 704), n_frames=2, batch=1)
    assert logits.shape == (1, 12, 88, 16, 44) and torch.isfinite(logits).all()
    logits.softmax(dim=2)[:, :6, 10:30].sum().backward()
    assert hidden.grad.abs().sum() > 0 and stereo.grad is None
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in branch.parameters())


def test_an_unknown_stereo_cost_or_a_stride_it_cannot_reach_is_refused():
    cfg = load_config("tiny", {"model": {"temporal_stereo": True, "stereo_cost": "census"},
                               "data": {"num_input_frames": 2}})
    with pytest.raises(ValueError, match="model.stereo_cost must be one of correlation, authors"):
        LangOccNet(cfg)
    with pytest.raises(ValueError, match="lifting stride of 4 x 2"):
        BEVStereoDepth(32, 8, 2)


@pytest.mark.parametrize("validity", ["projection", "first_channel"])
def test_which_bins_get_the_bias_by_projection_or_as_bevstereo_where_the_first_channel_samples_zero(validity):
    """model.stereo_validity. The previous image's features are 0 in its left half (as post-ReLU maps often are);
    seen from 1.5 m to the side, a cell's bins land in either half. BEVStereo's test (first_channel) adds b = 5 to
    the bins that sample exactly 0 there although the camera sees them; the projection test adds nothing to bins it
    sees. Read off q: log q_k(b) - log q_k(0) = -b [flagged_k] + const per cell."""
    T_now, T_prev = pose(0.0, 0.0), pose(0.0, 1.5)
    now = plane_texture(T_now, 5.0, cells="corners").abs() + 1.0
    prev = plane_texture(T_prev, 5.0, cells="corners").abs() + 1.0
    prev[:, :, : w // 2] = 0.0
    points = frustum_points(_one(K), _one(T_now), (H, W), (h, w), DEPTHS, "corners")
    lq = {b: sad_cost_probabilities(_one(now), _one(prev), points, _one(K), _one(T_prev), (H, W), bias=b,
                                    cells="corners", validity=validity)[0, 0].log() for b in (0.0, INVALID_BIAS)}
    shift = lq[INVALID_BIAS] - lq[0.0]  # (D, h, w)
    grid, valid = project_to_camera(points, _one(K), _one(T_prev), (H, W), "corners")
    x = ((grid[0, 0, ..., 0] + 1) / 2 * (w - 1))  # sampled column, in cells
    zero = valid[0, 0] & (x <= w // 2 - 1.5)
    lit = valid[0, 0] & (x >= w // 2 + 0.5)
    both = zero.any(dim=0) & lit.any(dim=0)  # cells with bins in both halves
    assert both.sum() >= 20
    d_zero = (shift * zero).sum(dim=0)[both] / zero.sum(dim=0)[both]
    d_lit = (shift * lit).sum(dim=0)[both] / lit.sum(dim=0)[both]
    expect = -INVALID_BIAS if validity == "first_channel" else 0.0
    torch.testing.assert_close(d_zero - d_lit, torch.full_like(d_zero, expect), atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="stereo_validity"):
        sad_cost_probabilities(_one(now), _one(prev), points, _one(K), _one(T_prev), (H, W), validity="zeros")
