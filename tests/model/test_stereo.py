"""model.temporal_stereo with ``model.stereo_cost: correlation``: the cost volume over the depth bins against the
previous keyframe (langocc.model.stereo)."""
import pytest
import torch

from langocc.config import load_config
from langocc.errors import ConfigError
from langocc.model import LangOccNet
from langocc.model.lifting import depth_bin_centres, frustum_points
from langocc.model.stereo import cost_volume, project_to_camera

from fixtures.stereo import (DEPTHS, H, K, W, h, w, moving_rig, plane_texture as _plane_texture, pose as _pose,
                             stereo_tiny)

torch.set_num_threads(2)


def _plane_cost(T_now, T_prev, depth):
    feats_now = _plane_texture(T_now, T_now[0, 3].item() + depth)
    feats_prev = _plane_texture(T_prev, T_now[0, 3].item() + depth)
    points = frustum_points(K[None, None], T_now[None, None], (H, W), (h, w), DEPTHS)
    return cost_volume(feats_now[None, None], feats_prev[None, None], points, K[None, None], T_prev[None, None],
                       (H, W))


@pytest.mark.parametrize("motion", [(0.0, 1.5, 0.0), (-1.0, 1.5, 0.0), (-1.5, -1.5, 3.0), (0.0, -2.0, -2.0)],
                         ids=["sideways", "forward+sideways", "forward+sideways+yaw", "sideways+yaw"])
def test_the_cost_volume_peaks_at_the_true_depth_of_a_textured_plane(motion):
    """A fronto-parallel plane at z-depth 5 m (bin 4 of the cpu preset's 1 m bins); at the previous keyframe the
    camera stood 1.5 - 2 m to the side, up to 1.5 m behind, turned by up to 3 degrees. Where the neighbouring bins
    sample the previous image at least half a cell away from the true bin (the bins are resolvable at stride 8),
    the cost (mean over the groups) peaks at the true bin in >= 95 % of the cells; everywhere it peaks within one
    bin of it in >= 95 %; the mean over the cells peaks at the true bin."""
    dx, dy, yaw = motion
    depth, k_true = 5.0, 4
    assert DEPTHS[k_true] == depth
    T_now, T_prev = _pose(0.0, 0.0), _pose(dx, dy, yaw)
    cost, valid = _plane_cost(T_now, T_prev, depth)
    assert cost.shape == (1, 1, 8, len(DEPTHS), h, w) and valid.shape == (1, 1, len(DEPTHS), h, w)
    c, valid = cost[0, 0].mean(dim=0), valid[0, 0]  # (D, h, w)
    seen = valid[k_true]
    points = frustum_points(K[None, None], T_now[None, None], (H, W), (h, w), DEPTHS)
    grid = project_to_camera(points, K[None, None], T_prev[None, None], (H, W))[0][0, 0]
    cells = (grid + 1) / 2 * torch.tensor([w, h])  # sample positions in previous-image cells
    apart = torch.minimum((cells[k_true] - cells[k_true - 1]).norm(dim=-1),
                          (cells[k_true] - cells[k_true + 1]).norm(dim=-1))
    resolvable = seen & valid[k_true - 1] & valid[k_true + 1] & (apart >= 0.5)
    assert resolvable.float().mean() > 0.5
    peak = c.argmax(dim=0)
    hit = (peak == k_true)[resolvable].float().mean().item()
    assert hit >= 0.95, f"the cost peaks at the true bin in {hit:.1%} of the resolvable cells"
    near = ((peak - k_true).abs() <= 1)[seen].float().mean().item()
    assert near >= 0.95, f"the cost peaks within one bin of the true one in {near:.1%} of the cells"
    profile = torch.stack([c[k][seen].mean() for k in range(len(DEPTHS))])
    assert profile.argmax() == k_true and profile[k_true] > 1.15 * profile[[k_true - 1, k_true + 1]].max()


def test_a_point_whose_projection_leaves_the_previous_image_or_lies_behind_it_is_masked():
    """The previous camera stood 6 m ahead and 3 m to the left: the near bins of many cells lie behind it and the
    projections of others leave its image. The mask equals an independent per-point projection, and masked bins
    have exactly zero cost."""
    T_now, T_prev = _pose(0.0, 0.0), _pose(6.0, 3.0)
    feats = torch.randn(1, 1, 32, h, w, generator=torch.Generator().manual_seed(1))
    points = frustum_points(K[None, None], T_now[None, None], (H, W), (h, w), DEPTHS)
    cost, valid = cost_volume(feats, torch.randn_like(feats), points, K[None, None], T_prev[None, None], (H, W))
    x_cam = (points[0, 0] - T_prev[:3, 3]) @ T_prev[:3, :3]  # R^T (x - t), (D, h, w, 3)
    z = x_cam[..., 2]
    uv = (x_cam @ K.T)[..., :2] / z[..., None].clamp_min(1e-6)
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= H - 0.5)
    expected = (z > 1e-3) & inside
    assert (~expected).any() and expected.any() and (z <= 0).any()  # both kinds of masked points occur
    edge = torch.stack([uv[..., 0] + 0.5, W - 0.5 - uv[..., 0], uv[..., 1] + 0.5, H - 0.5 - uv[..., 1]]).abs()
    clear = edge.min(dim=0).values > 1e-3  # not on the image border itself (float rounding decides there)
    assert torch.equal(valid[0, 0][clear], expected[clear])
    assert (cost[0, 0][:, ~valid[0, 0]] == 0).all()
    grid, ok = project_to_camera(points, K[None, None], T_prev[None, None], (H, W))
    assert torch.equal(ok, valid) and (grid[~ok] == -2).all() and (grid[ok].abs() <= 1).all()


def _stereo_tiny(**data):
    return stereo_tiny("correlation", **data)


def test_stereo_at_the_tiny_preset_runs_forward_and_backward_and_trains_the_stereo_layers():
    cfg, net = _stereo_tiny()
    assert net.encoder.stereo is not None
    K2, T2 = moving_rig(2)
    images = torch.rand(1, 12, 3, 64, 112, generator=torch.Generator().manual_seed(2))
    out = net.train()(images, K2, T2, n_frames=2)
    (out.density.mean() + out.basis.square().mean()).backward()
    grads = {n: p.grad for n, p in net.named_parameters() if n.startswith("encoder.stereo.")}
    assert len(grads) == 6  # proj (weight, bias), two Conv3d (weight, bias)
    for name, g in grads.items():
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
    assert all(p.grad is not None for n, p in net.named_parameters() if n.startswith("encoder.depth_net."))


def test_temporal_stereo_needs_two_input_frames_in_a_config():
    with pytest.raises(ConfigError, match="model.temporal_stereo=true, data.num_input_frames=1"):
        load_config("tiny", {"model": {"temporal_stereo": True}})
    assert load_config("tiny").model.temporal_stereo is False


def _mono_twin(cfg, net):
    """The same network without the stereo layers (same weights otherwise)."""
    cfg.model.temporal_stereo = False
    mono = LangOccNet(cfg)
    missing, unexpected = mono.load_state_dict(net.state_dict(), strict=False)
    assert not missing and all(k.startswith("encoder.stereo.") for k in unexpected)
    return mono.eval()


def test_a_keyframe_given_as_its_own_previous_one_gives_the_monocular_depth():
    """Zero motion (the scene's first keyframe, or a standing ego): every depth bin projects back onto the cell
    itself, the cost is flat along the depth, so the stereo term adds a per-cell constant to the logits and the
    depth distribution is exactly the monocular one; the output is finite and equals the network without stereo
    (and with one input keyframe, which reads the stereo network monocularly)."""
    cfg, net = _stereo_tiny()
    net.eval()
    K1, T1 = moving_rig(1)
    images = torch.rand(1, 6, 3, 64, 112, generator=torch.Generator().manual_seed(3))
    twice = (images.repeat(1, 2, 1, 1, 1), K1.repeat(1, 2, 1, 1), T1.repeat(1, 2, 1, 1))
    enc = net.encoder
    with torch.no_grad():
        from langocc.model.langocc_net import resize_inputs

        img2, Kr = resize_inputs(*twice[:2], tuple(cfg.model.image_size))
        stereo_depth, _ = enc.depth_and_context(img2, Kr, twice[2], n_frames=2)
        mono_depth, _ = enc.depth_and_context(img2)
        assert torch.isfinite(stereo_depth).all()
        assert torch.allclose(stereo_depth, mono_depth, atol=1e-6)
        # the logits did change (by a per-cell constant): the stereo term ran
        neck = enc.neck_features(img2)
        logits = enc.depth_net(neck)[:, : enc.n_depth].reshape(1, 12, enc.n_depth, *neck.shape[-2:])
        pts = frustum_points(Kr, twice[2], img2.shape[-2:], tuple(neck.shape[-2:]), enc.depths)
        delta = enc.stereo(logits, neck, pts, Kr, twice[2], tuple(img2.shape[-2:]), 2) - logits
        assert delta[:, :6].abs().max() > 0 and torch.equal(delta[:, 6:], torch.zeros_like(delta[:, 6:]))
        assert torch.allclose(delta[:, :6], delta[:, :6, :1].expand_as(delta[:, :6]), atol=1e-5)
        out = net(*twice, n_frames=2)
        mono = _mono_twin(cfg, net)
        ref = mono(*twice, n_frames=2)
        one = net(images, K1, T1)
    assert out.is_finite()
    assert torch.allclose(out.density, ref.density, atol=1e-5)
    assert torch.allclose(out.features, ref.features, atol=1e-5)
    assert torch.allclose(one.density, ref.density, atol=1e-5)


def test_with_motion_the_stereo_depth_differs_from_the_monocular_one_only_for_the_current_keyframe():
    cfg, net = _stereo_tiny()
    net.eval()
    K2, T2 = moving_rig(2)
    images = torch.rand(1, 12, 3, 64, 112, generator=torch.Generator().manual_seed(4))
    from langocc.model.langocc_net import resize_inputs

    with torch.no_grad():
        img, Kr = resize_inputs(images, K2, tuple(cfg.model.image_size))
        stereo_depth, _ = net.encoder.depth_and_context(img, Kr, T2, n_frames=2)
        mono_depth, _ = net.encoder.depth_and_context(img)
    assert torch.allclose(stereo_depth.sum(dim=2), torch.ones(()), atol=1e-5)
    assert not torch.allclose(stereo_depth[:, :6], mono_depth[:, :6], atol=1e-4)
    assert torch.allclose(stereo_depth[:, 6:], mono_depth[:, 6:])  # the oldest keyframe keeps the mono depth


def test_the_stereo_layers_at_the_paper_shapes():
    """The paper's lifting shapes (6 cameras x 2 keyframes, 256 x 704 input at stride 16: 16 x 44 cells, 88 bins,
    256 neck channels): forward and backward of the refinement alone, without the backbone."""
    from fixtures.model import ring_cameras

    from langocc.model.stereo import TemporalStereo

    K6, T6 = ring_cameras(6, 256, 704)
    T_prev = T6.clone()
    T_prev[..., 0, 3] -= 2.0
    Ks, Ts = K6.repeat(1, 2, 1, 1), torch.cat([T6, T_prev], dim=1)
    depths = depth_bin_centres((1.0, 45.0, 0.5))
    assert len(depths) == 88
    torch.manual_seed(0)
    stereo = TemporalStereo(256)
    neck = torch.rand(12, 256, 16, 44, requires_grad=True)
    logits = torch.randn(1, 12, 88, 16, 44)
    points = frustum_points(Ks, Ts, (256, 704), (16, 44), depths)
    out = stereo(logits, neck, points, Ks, Ts, (256, 704), n_frames=2)
    assert out.shape == logits.shape and torch.isfinite(out).all()
    out.softmax(dim=2)[:, :6, 10:30].sum().backward()
    assert neck.grad[:6].abs().sum() > 0 and neck.grad[6:].abs().sum() > 0  # current and previous features learn
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stereo.parameters())


def test_stereo_leaves_the_initial_weights_of_the_other_layers_unchanged():
    """The same seed gives the same initial network with and without stereo, but for the stereo layers (a mono vs
    stereo ablation then starts both runs from the same weights)."""
    cfg, net = _stereo_tiny()
    cfg.model.temporal_stereo = False
    torch.manual_seed(0)
    mono = LangOccNet(cfg).state_dict()
    stereo = {k: v for k, v in net.state_dict().items() if not k.startswith("encoder.stereo.")}
    assert stereo.keys() == mono.keys() and all(torch.equal(stereo[k], mono[k]) for k in mono)


def test_the_geometry_stays_float32_under_autocast():
    """Under bf16 autocast (the trainer's on CUDA) the frustum points and their projection are computed in
    float32: bf16 matmuls would move the paper's frustum points by up to 0.3 m and the projections by pixels."""
    from fixtures.model import ring_cameras

    K6, T6 = ring_cameras(6, 256, 704)
    T_prev = T6.clone()
    T_prev[..., 0, 3] -= 2.0
    depths = depth_bin_centres((1.0, 45.0, 0.5))
    points = frustum_points(K6, T6, (256, 704), (16, 44), depths)
    grid, valid = project_to_camera(points, K6, T_prev, (256, 704))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        points_amp = frustum_points(K6, T6, (256, 704), (16, 44), depths)
        grid_amp, valid_amp = project_to_camera(points_amp, K6, T_prev, (256, 704))
        feats = torch.randn(1, 6, 32, 16, 44).bfloat16()
        cost, _ = cost_volume(feats, feats, points_amp, K6, T_prev, (256, 704))
    assert points_amp.dtype == torch.float32 and torch.equal(points_amp, points)
    assert torch.equal(grid_amp, grid) and torch.equal(valid_amp, valid)
    assert cost.dtype == torch.float32 and torch.isfinite(cost).all()
