"""model.unit_features: every voxel feature has norm 1 (head_hidden <= L), a rendered feature's norm is at most the
ray's opacity, and the factored fast path still equals the dense reference (values and gradients)."""
import pytest
import torch

from langocc.config import load_config
from langocc.losses import mse, ray_weights_from_opacity
from langocc.model import LangOccNet
from langocc.rendering import render_outputs

from fixtures.model import rig_inputs_and_rays




def _setup(hidden, L):
    cfg = load_config("tiny")
    cfg.model.feature_dim = L
    cfg.model.head_hidden = hidden
    cfg.model.unit_features = True
    cfg.model.normalize_voxel_features = False  # the bound itself, without the authors' per-voxel normalisation
    cfg.render.n_samples = 24
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    with torch.no_grad():
        net.density_head.net[-1].bias.fill_(-1.0)
    H, W = cfg.model.image_size
    inputs, origins, dirs, target = rig_inputs_and_rays(H, W, 3, 150, L)
    return cfg, net, inputs, origins, dirs, target


@pytest.mark.parametrize("hidden,L,exact", [(16, 24, True), (32, 12, False)])
def test_voxel_feature_norm_is_bounded(hidden, L, exact):
    cfg, net, inputs, *_ = _setup(hidden, L)
    with torch.no_grad():
        norms = net(*inputs).features.norm(dim=1)
    assert norms.max() <= 1.0 + 1e-5
    if exact:
        assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5)
    else:
        assert norms.min() < 0.99  # K > L: a projection, not an isometry


def test_rendered_norm_at_most_opacity_and_fast_equals_reference():
    cfg, net, inputs, origins, dirs, target = _setup(16, 24)
    res, grads = {}, {}
    for fast in (False, True):
        cfg.render.fast = fast
        net.zero_grad(set_to_none=True)
        r = render_outputs(net(*inputs), [origins], [dirs], cfg.grid, cfg.render, training=True,
                           generator=torch.Generator().manual_seed(3))[0]
        mse(r.features, target, ray_weights_from_opacity(r.opacity), normalize_pred=False).backward()
        res[fast] = r
        grads[fast] = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    for r in res.values():
        assert (r.features.detach().norm(dim=1) <= r.opacity.detach() + 1e-5).all()
    assert torch.allclose(res[True].features, res[False].features, atol=1e-4)
    assert grads[True].keys() == grads[False].keys()
    for n in grads[True]:
        assert torch.allclose(grads[True][n], grads[False][n], atol=1e-4, rtol=1e-4), n


@pytest.mark.parametrize("c_in,c_out", [(8, 20), (20, 8)])
def test_semi_orthogonal_layer_stays_semi_orthogonal_under_adamw(c_in, c_out):
    from langocc.model.heads import SemiOrthogonalLinear

    torch.manual_seed(0)
    layer = SemiOrthogonalLinear(c_in, c_out)
    opt = torch.optim.AdamW(layer.parameters(), lr=1e-2, weight_decay=1e-2)
    z = torch.nn.functional.normalize(torch.randn(64, c_in), dim=-1)
    target = torch.nn.functional.normalize(torch.randn(64, c_out), dim=-1)
    first = None
    for _ in range(30):
        opt.zero_grad()
        loss = ((layer(z) - target) ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
        first = float(loss) if first is None else first
    W = layer.weight.detach()
    gram = W.T @ W if c_in <= c_out else W @ W.T
    assert torch.allclose(gram, torch.eye(min(c_in, c_out)), atol=1e-5)
    assert float(loss) < first  # it learns (and W never collapses to 0)
