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


def test_mean_is_over_all_rays_even_those_without_weight():
    g = _unit(4, 5)
    w = torch.tensor([1.0, 0.0, 0.0, 0.0])
    pred = g.clone()
    pred[0] = -g[0]
    assert cos_guided_mse(pred, g, w).item() == pytest.approx(16.0 / 4, rel=1e-5)


def test_rgb_mse_and_registry():
    rgb = torch.tensor([[0.2, 0.4, 0.6], [1.0, 1.0, 1.0]])
    tgt = torch.tensor([[0.2, 0.4, 0.9], [1.0, 1.0, 1.0]])
    assert rgb_mse(rgb, tgt, torch.ones(2)).item() == pytest.approx(0.09 / 3 / 2, rel=1e-5)
    assert set(LOSSES) == {"cos_guided_mse", "mse", "cosine", "rgb_l1", "rgb_mse"}
    assert get_loss("mse") is mse
    with pytest.raises(ValueError, match="unknown loss 'cos'"):
        get_loss("cos")
    with pytest.raises(ValueError, match=r"\[R, C\]"):
        mse(torch.zeros(3, 2), torch.zeros(3, 3), torch.ones(3))
