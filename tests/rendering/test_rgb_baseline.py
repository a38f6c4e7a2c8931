"""The RGB-rendering baseline's colours (``model.rgb_render``) and its L1 loss."""
import pytest
import torch

from langocc.config import GridConfig, load_config
from langocc.losses import rgb_l1
from langocc.model.heads import sh_to_rgb
from langocc.rgb_baseline import ray_colours, sample_colours, sh_basis_without_phase
from langocc.rendering import render_outputs


def _nerfstudio_basis(d: torch.Tensor) -> torch.Tensor:
    """nerfstudio's components_from_spherical_harmonics for 3 levels (the authors' sh_deg = 3), written out."""
    x, y, z = d.unbind(-1)
    return torch.stack([torch.full_like(x, 0.28209479177387814), 0.4886025119029199 * y, 0.4886025119029199 * z,
                        0.4886025119029199 * x, 1.0925484305920792 * x * y, 1.0925484305920792 * y * z,
                        0.9461746957575601 * z * z - 0.31539156525251999, 1.0925484305920792 * x * z,
                        0.5462742152960396 * (x * x - y * y)], dim=-1)


def test_basis_has_the_authors_signs():
    d = torch.nn.functional.normalize(torch.randn(50, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    assert torch.allclose(sh_basis_without_phase(d, 2), _nerfstudio_basis(d), atol=1e-6)
    assert sh_basis_without_phase(d, 3).shape == (50, 16)


def _line_grid():
    # two voxels along x with centres at x = 0.5 and 1.5 (grid.lookup centres)
    return GridConfig(bounds=(0.0, 0.0, 0.0, 2.0, 1.0, 1.0), shape=(2, 1, 1))


def test_each_sample_is_clipped_before_the_sum_along_the_ray():
    grid = _line_grid()
    y0 = 0.28209479177387814
    coeffs = torch.zeros(3, 2, 1, 1)  # degree 0: one coefficient per colour
    coeffs[:, 0] = 2.0 / y0  # raw colour 2.0 in the first voxel
    coeffs[:, 1] = -0.5 / y0  # raw colour -0.5 in the second
    origins, dirs = torch.tensor([[0.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]])
    t, w = torch.tensor([[0.5, 1.5]]), torch.tensor([[0.5, 0.5]])
    colour = sample_colours(coeffs, w, t, origins, dirs, grid, degree=0)
    assert torch.allclose(colour, torch.full((1, 3), 0.5))  # 0.5 * clip(2) + 0.5 * clip(-0.5)
    accumulated_then_clipped = (0.5 * 2.0 + 0.5 * -0.5)
    assert colour[0, 0].item() != pytest.approx(min(1.0, accumulated_then_clipped))


def test_colours_follow_the_coefficients_and_the_weights_with_gradients():
    grid = _line_grid()
    g = torch.Generator().manual_seed(1)
    coeffs = torch.rand(27, 2, 1, 1, generator=g).requires_grad_(True)
    origins = torch.tensor([[0.0, 0.5, 0.5], [0.0, 0.4, 0.6]])
    dirs = torch.nn.functional.normalize(torch.tensor([[1.0, 0.1, 0.0], [1.0, 0.0, 0.2]]), dim=-1)
    t = torch.tensor([[0.5, 1.5], [0.7, 1.2]])
    w = torch.tensor([[0.3, 0.6], [0.2, 0.1]], requires_grad=True)
    colour = sample_colours(coeffs, w, t, origins, dirs, grid, degree=2)
    # reference: one sample at a time, linear interpolation along x between the two voxel centres
    basis = _nerfstudio_basis(dirs)
    ref = torch.zeros(2, 3)
    for r in range(2):
        for s in range(2):
            x = origins[r, 0] + t[r, s] * dirs[r, 0]
            a = torch.clamp(x - 0.5, 0.0, 1.0)
            c = (1 - a) * coeffs[:, 0, 0, 0] + a * coeffs[:, 1, 0, 0]
            ref[r] += w[r, s] * (c.view(3, 9) @ basis[r]).clamp(0, 1)
    assert torch.allclose(colour, ref, atol=1e-6)
    colour.sum().backward()
    assert coeffs.grad.abs().sum() > 0 and w.grad.abs().sum() > 0


def test_ray_colours_on_the_network_authors_and_ray_sigmoid():
    from langocc.model import LangOccNet

    cfg = load_config("tiny", {"model": {"rgb_head": True, "sh_degree": 2}})
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    images = torch.rand(1, 6, 3, 64, 112)
    K = torch.tensor([[60.0, 0, 56], [0, 60.0, 32], [0, 0, 1]]).expand(1, 6, 3, 3)
    T = torch.eye(4).expand(1, 6, 4, 4).clone()
    out = net(images, K, T)
    origins = [torch.zeros(32, 3)]
    dirs = [torch.nn.functional.normalize(torch.randn(32, 3) * torch.tensor([1.0, 1.0, 0.1]), dim=-1)]
    results = render_outputs(out, origins, dirs, cfg.grid, cfg.render, training=False)
    cfg.model.rgb_render = "ray_sigmoid"
    (ours,) = ray_colours(out, results, origins, dirs, cfg.model, cfg.grid)
    assert torch.allclose(ours.features, sh_to_rgb(results[0].features, dirs[0], 2))
    cfg.model.rgb_render = "authors"
    (theirs,) = ray_colours(out, results, origins, dirs, cfg.model, cfg.grid)
    assert theirs.features.shape == (32, 3)
    assert (theirs.features >= 0).all() and (theirs.features <= results[0].opacity[:, None] + 1e-6).all()
    theirs.features.sum().backward()
    assert net.feature_head.projection.weight.grad.abs().sum() > 0
    assert net.density_head.net[-1].weight.grad.abs().sum() > 0
    cfg.model.rgb_render = "sh"
    with pytest.raises(ValueError, match="model.rgb_render"):
        ray_colours(out, results, origins, dirs, cfg.model, cfg.grid)


def test_rgb_l1_is_the_ray_weighted_mean_absolute_error():
    pred = torch.tensor([[0.2, 0.4, 0.6], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    tgt = torch.tensor([[0.2, 0.4, 0.9], [1.0, 0.7, 1.0], [1.0, 1.0, 1.0]])
    w = torch.tensor([1.0, 1.0, 0.0])  # the third ray met no density: no loss, but it counts in the mean
    assert rgb_l1(pred, tgt, w).item() == pytest.approx((0.3 / 3 + 0.3 / 3) / 3, rel=1e-6)
    with pytest.raises(ValueError, match="normalize_pred"):
        rgb_l1(pred, tgt, w, normalize_pred=True)


def test_paper_preset_renders_the_rgb_baseline_as_the_authors():
    assert load_config("paper").model.rgb_render == "authors"
