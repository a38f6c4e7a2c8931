"""Feature-distillation losses: constants, normalisation, stop-gradient, zero-weight rays."""
import pytest
import torch
import torch.nn.functional as F

from langocc.losses import LOSSES, cos_guided_mse, cosine, get_loss, mse, ray_weights_from_opacity, rgb_mse


def _unit(*shape, seed=0):
    return F.normalize(torch.randn(*shape, generator=torch.Generator().manual_seed(seed)), dim=-1)


def test_identical_features_give_zero_and_opposite_give_the_hand_value():
    g = _unit(6, 8)
    w = torch.ones(6)
    for fn in (cos_guided_mse, mse, cosine):
        assert fn(g.clone(), g, w).item() == pytest.approx(0.0, abs=1e-6)
    # pred = -target (unit): cos = -1 -> guide 2 (1 + 1) = 4, ||p - g||^2 = 4 -> 16 per ray
    assert cos_guided_mse(-g, g, w).item() == pytest.approx(16.0, rel=1e-5)
    assert mse(-g, g, w).item() == pytest.approx(4.0, rel=1e-5)
    assert cosine(-g, g, w).item() == pytest.approx(2.0, rel=1e-5)


def test_prediction_is_l2_normalised_before_the_loss():
    g = _unit(5, 4)
    assert cos_guided_mse(7.5 * g, g, torch.ones(5)).item() == pytest.approx(0.0, abs=1e-6)
    assert mse(7.5 * g, g, torch.ones(5), normalize_pred=False).item() > 1.0


def test_guide_weight_is_detached():
    pred = torch.randn(4, 6, requires_grad=True)
    target = _unit(4, 6, seed=1)
    w = torch.tensor([1.0, 0.5, 1.0, 0.0])
    cos_guided_mse(pred, target, w).backward()
    p = F.normalize(pred.detach(), dim=-1)
    guide = 2 * (1 - (p * target).sum(-1)) * w
    pred2 = pred.detach().clone().requires_grad_(True)
    manual = (guide * ((F.normalize(pred2, dim=-1) - target) ** 2).sum(-1)).mean()
    manual.backward()
    assert torch.allclose(pred.grad, pred2.grad, atol=1e-6)


def test_rays_with_zero_weight_get_no_loss_or_gradient():
    opacity = torch.tensor([0.0, 0.3, 0.0, 1.0])
    w = ray_weights_from_opacity(opacity)
    assert w.tolist() == [0.0, 1.0, 0.0, 1.0]
    pred = torch.zeros(4, 3)
    pred[1:] = torch.randn(3, 3)
    pred.requires_grad_(True)
    target = _unit(4, 3)
    for fn in (cos_guided_mse, mse, cosine):
        pred.grad = None
        fn(pred, target, w).backward()
        assert torch.all(pred.grad[[0, 2]] == 0) and torch.all(torch.isfinite(pred.grad))
        assert pred.grad[1].abs().sum() > 0


def test_mean_is_over_all_rays_as_in_the_anchor():
    g = _unit(4, 5)
    w = torch.tensor([1.0, 0.0, 0.0, 0.0])
    pred = g.clone()
    pred[0] = -g[0]
    assert cos_guided_mse(pred, g, w).item() == pytest.approx(16.0 / 4, rel=1e-5)


def test_rgb_mse_and_registry():
    rgb = torch.tensor([[0.2, 0.4, 0.6], [1.0, 1.0, 1.0]])
    tgt = torch.tensor([[0.2, 0.4, 0.9], [1.0, 1.0, 1.0]])
    assert rgb_mse(rgb, tgt, torch.ones(2)).item() == pytest.approx(0.09 / 3 / 2, rel=1e-5)
    assert set(LOSSES) == {"cos_guided_mse", "mse", "cosine", "rgb_mse"}
    assert get_loss("mse") is mse
    with pytest.raises(ValueError, match="unknown loss 'cos'"):
        get_loss("cos")
    with pytest.raises(ValueError, match=r"\[R, C\]"):
        mse(torch.zeros(3, 2), torch.zeros(3, 3), torch.ones(3))


def test_lidar_depth_l1_hand_values_and_skipped_rays():
    from langocc.losses import lidar_depth_l1

    depth = torch.tensor([11.0, 0.0, 5.0, 3.0])
    opacity = torch.tensor([1.0, 0.0, 0.5, 1.0])
    distance = torch.tensor([10.0, 40.0, 20.0, float("nan")])
    # ray 0: |11 - 10| / 10 = 0.1; ray 1: transparent, ends at far = 40 = d -> 0; ray 2: |5 + 0.5 * 40 - 20| / 20
    # = 0.25; ray 3 has no LiDAR distance and is skipped
    assert lidar_depth_l1(depth, opacity, distance, far=40.0).item() == pytest.approx((0.1 + 0.0 + 0.25) / 3)
    none = lidar_depth_l1(depth, opacity, torch.full((4,), float("nan")), far=40.0)
    assert none.item() == 0.0
    with pytest.raises(ValueError, match="same shape"):
        lidar_depth_l1(depth, opacity, distance[:3], far=40.0)


def test_lidar_depth_l1_gradient_moves_the_depth_towards_the_lidar():
    from langocc.losses import lidar_depth_l1

    depth = torch.tensor([12.0], requires_grad=True)
    lidar_depth_l1(depth, torch.ones(1), torch.tensor([10.0]), far=40.0).backward()
    assert depth.grad.item() == pytest.approx(0.1)


def test_lidar_occupancy_points_lie_behind_the_return_and_in_front_of_it():
    from langocc.losses import lidar_occupancy_points

    o = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    u = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    d = torch.tensor([10.0, 0.8, float("nan")])  # ray 1 is shorter than near + margin, ray 2 has no return
    occ, free = lidar_occupancy_points(o, u, d, near=0.5, n_free=64, behind=0.2, margin=1.0,
                                       generator=torch.Generator().manual_seed(0))
    assert torch.allclose(occ, torch.tensor([[10.2, 0.0, 1.0]]))
    assert free.shape == (64, 3) and torch.all(free[:, 1:] == torch.tensor([0.0, 1.0]))
    assert free[:, 0].min() >= 0.5 and free[:, 0].max() <= 9.0 and free[:, 0].std() > 1.0


def test_occupancy_bce_hand_values():
    from langocc.losses import occupancy_bce

    p_occ, p_free = torch.tensor([0.5, 1.0]), torch.tensor([0.0, 0.75])
    # occupied: (-log 0.5 - log 1) / 2; free: (-log 1 - log 0.25) / 2
    expected = 0.5 * float(torch.log(torch.tensor(2.0))) + 0.5 * float(torch.log(torch.tensor(4.0)))
    assert occupancy_bce(p_occ, p_free).item() == pytest.approx(expected, rel=1e-4)
    assert occupancy_bce(torch.empty(0), torch.empty(0)).item() == 0.0


def test_image_distill_cosine_hand_values_resampling_and_empty_cells():
    from langocc.losses import image_distill_cosine

    t = F.normalize(torch.randn(2, 5, 3, 4), dim=1)
    assert float(image_distill_cosine(3.0 * t, t)) == pytest.approx(0.0, abs=1e-6)  # scale-free
    assert float(image_distill_cosine(-t, t)) == pytest.approx(2.0, abs=1e-6)
    # a constant prediction on a coarser grid is resampled to the teacher's cells: still the same constant
    c = torch.zeros(2, 5, 1, 2)
    c[:, 0] = 1.0
    t2 = torch.zeros(2, 5, 3, 4)
    t2[:, 0] = 1.0
    t2[:, 1, 0, 0] = 1.0  # one cell at 45 degrees
    expect = (1.0 - 2 ** -0.5) / 12
    assert float(image_distill_cosine(c, t2)) == pytest.approx(expect, rel=1e-5)
    # cells with a zero teacher feature are left out of the mean
    t2[:, :, 2] = 0.0
    assert float(image_distill_cosine(c, t2)) == pytest.approx((1.0 - 2 ** -0.5) / 8, rel=1e-5)
    assert float(image_distill_cosine(c, torch.zeros(2, 5, 3, 4))) == 0.0
    with pytest.raises(ValueError, match="agree in M and L"):
        image_distill_cosine(torch.zeros(2, 4, 3, 4), t)


def test_image_distill_cosine_balance_weighs_regions_alike():
    from langocc.losses import image_distill_cosine

    # one map: 11 cells of feature a, 1 cell of feature b; the prediction is a everywhere (wrong on b only)
    a, b = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0])
    t = a.view(1, 3, 1, 1).repeat(1, 1, 3, 4)
    t[0, :, 2, 3] = b
    p = a.view(1, 3, 1, 1).repeat(1, 1, 3, 4).requires_grad_(True)
    assert float(image_distill_cosine(p, t)) == pytest.approx(1.0 / 12, rel=1e-6)
    # each region counts once: (11 * (1/11) * 0 + 1 * 1) / (11 * (1/11) + 1) = 1/2
    balanced = image_distill_cosine(p, t, balance=0.9)
    assert float(balanced) == pytest.approx(0.5, rel=1e-6)
    balanced.backward()  # the weights are constants; the gradient reaches the prediction only
    assert p.grad is not None and torch.isfinite(p.grad).all()
    g_bal = p.grad[0, :, 2, 3].clone()
    p.grad = None
    image_distill_cosine(p, t).backward()
    # at the wrong cell the balanced loss pulls with weight 1/2, the cell mean with 1/12: six times as hard
    assert g_bal.abs().sum() > 0 and torch.allclose(g_bal, 6.0 * p.grad[0, :, 2, 3], atol=1e-6)
    # a second map is weighed by its own regions; zero teacher cells are left out of the counts and the mean
    t2 = torch.cat([t, torch.zeros(1, 3, 3, 4)])
    t2[1, :, 0, 0] = a
    p2 = torch.cat([p.detach(), a.view(1, 3, 1, 1).repeat(1, 1, 3, 4)])
    assert float(image_distill_cosine(p2, t2, balance=0.9)) == pytest.approx(1.0 / 3, rel=1e-6)  # (0 + 1 + 0) / 3
    # a threshold below two regions' cosine merges them into one: back to the cell mean
    t3 = t.clone()
    t3[0, :, 2, 3] = torch.tensor([0.8, 0.6, 0.0])  # cos 0.8 with a
    assert float(image_distill_cosine(p, t3, balance=0.9)) == pytest.approx(0.2 / 2, rel=1e-5)
    assert float(image_distill_cosine(p, t3, balance=0.7)) == pytest.approx(0.2 / 12, rel=1e-5)
    with pytest.raises(ValueError, match="balance must be a cosine threshold"):
        image_distill_cosine(p, t, balance=1.5)


def test_region_balance_weights_hand_values_and_precomputed_weights_give_the_same_loss():
    from langocc.losses import image_distill_cosine, region_balance_weights

    a, b = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0])
    t = a.view(1, 3, 1, 1).repeat(2, 1, 3, 4)
    t[0, :, 2, 3] = b  # map 0: 11 cells of a, 1 of b
    t[1, :, 0, :] = 0.0  # map 1: 8 cells of a, 4 zero cells
    w = region_balance_weights(t, 0.9)
    assert w.shape == (2, 12) and not w.requires_grad
    expect0 = torch.full((12,), 1.0 / 11)
    expect0[11] = 1.0
    assert torch.allclose(w[0], expect0)
    assert torch.allclose(w[1], torch.tensor([0.0] * 4 + [1.0 / 8] * 8))
    p = torch.randn(2, 3, 2, 2)  # resampled to 3 x 4 inside the loss
    assert float(image_distill_cosine(p, t, 0.9, w)) == float(image_distill_cosine(p, t, 0.9))
    with pytest.raises(ValueError, match=r"weights must be \[M, h \* w\] = \[2, 12\]"):
        image_distill_cosine(p, t, 0.9, w[:, :6])
    with pytest.raises(ValueError, match="for a balance > 0"):
        image_distill_cosine(p, t, 0.0, w)
    with pytest.raises(ValueError, match=r"cosine threshold in \(0, 1\]"):
        region_balance_weights(t, 0.0)
