"""benchmarks/temporal_readout.py: the transmittance of a view through a density slab, and the weighted readout."""
import math

import pytest
import torch
from fixtures.benchmarks import benchmark_module

from langocc.config import GridConfig

GRID = GridConfig(bounds=(-2.0, -8.0, -1.0, 14.0, 8.0, 3.0), shape=(16, 16, 4))  # 1 m voxels, centres at .5


def _slab() -> torch.Tensor:
    """Density 1 in the voxels whose centres are x = 4.5 and 5.5 (x in [4, 6]), 0 elsewhere: trilinear, the
    density along a line of constant y, z rises from 0 at 3.5 to 1 at 4.5 and falls from 5.5 to 0 at 6.5, so its
    integral across the slab is 2."""
    d = torch.zeros(GRID.shape)
    d[6:8] = 1.0  # voxel i covers x in [-2 + i, -1 + i]
    return d


def test_transmittance_through_a_slab_is_exp_of_its_integral_and_stops_a_margin_before_the_point():
    with benchmark_module("temporal_readout") as mod:
        o = torch.tensor([[0.0, 0.5, 0.5]])
        pts = torch.tensor([[10.0, 0.5, 0.5],   # behind the whole slab
                            [6.5, 0.5, 0.5],    # margin 1: the integral stops at 5.5, 0.5 + 1 = 1.5
                            [3.0, 0.5, 0.5]])   # in front of it
        T = mod.view_transmittance(_slab(), o, pts, GRID, margin=1.0, n_samples=400)
        assert T.shape == (1, 3)
        assert T[0, 0] == pytest.approx(math.exp(-2.0), rel=1e-3)
        assert T[0, 1] == pytest.approx(math.exp(-1.5), rel=1e-3)
        assert T[0, 2] == pytest.approx(1.0)
        near = mod.view_transmittance(_slab(), o, torch.tensor([[0.5, 0.5, 0.5]]), GRID, margin=1.0)
        assert near[0, 0] == 1.0  # closer than the margin: nothing is integrated


def test_the_weighted_readout_is_the_plain_one_where_nothing_blocks_and_drops_a_blocked_view():
    from langocc.model.langocc_net import LiftedPointReadout

    with benchmark_module("temporal_readout") as mod:
        torch.manual_seed(0)
        head = torch.nn.Conv2d(4, 6, 1)
        K = torch.tensor([[20.0, 0.0, 15.5], [0.0, 20.0, 11.5], [0.0, 0.0, 1.0]]).repeat(1, 2, 1, 1)
        T = torch.eye(4).repeat(1, 2, 1, 1)
        look_x = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera z along ego x
        T[0, :, :3, :3] = look_x
        T[0, 0, :3, 3] = torch.tensor([7.0, 0.5, 0.5])  # the current camera, past the slab
        T[0, 1, :3, 3] = torch.tensor([0.0, 0.5, 0.5])  # a previous keyframe's, behind it
        ctx = torch.randn(1, 2, 4, 6, 8)
        base = LiftedPointReadout(torch.zeros(1, *GRID.shape, 6), ctx, K, T, (24, 32), head, False, GRID)
        pts = torch.tensor([[10.0, 0.5, 0.5]])
        clear = mod.VisibilityWeightedReadout(base, torch.zeros(1, *GRID.shape)).parts(0, pts)[1]
        assert torch.allclose(clear, base.parts(0, pts)[1], atol=1e-5)
        blocked = mod.VisibilityWeightedReadout(base, 50 * _slab()[None]).parts(0, pts)[1]
        only_now = LiftedPointReadout(base.head_features, ctx[:, :1], K[:, :1], T[:, :1], (24, 32), head, False,
                                      GRID).parts(0, pts)[1]
        assert torch.allclose(blocked, only_now, atol=1e-4)  # the view through the slab weighs exp(-100)
        assert not torch.allclose(clear, only_now, atol=1e-3)


def test_agreement_weights_a_previous_view_by_its_cosine_with_the_current_ones():
    """agreement_power p: the previous camera's prediction enters with weight max(0, cos(pred_prev, pred_now))^p
    (in the 2D head's output space, where the lifted term is linear in the views)."""
    from langocc.model.langocc_net import LiftedPointReadout

    with benchmark_module("temporal_readout") as mod, torch.no_grad():
        torch.manual_seed(1)
        head = torch.nn.Conv2d(4, 6, 1)
        K = torch.tensor([[20.0, 0.0, 15.5], [0.0, 20.0, 11.5], [0.0, 0.0, 1.0]]).repeat(1, 2, 1, 1)
        T = torch.eye(4).repeat(1, 2, 1, 1)
        T[0, :, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        T[0, 0, :3, 3] = torch.tensor([7.0, 0.5, 0.5])
        T[0, 1, :3, 3] = torch.tensor([0.0, 0.5, 0.5])
        ctx = torch.randn(1, 2, 4, 6, 8)
        base = LiftedPointReadout(torch.zeros(1, *GRID.shape, 6), ctx, K, T, (24, 32), head, False, GRID)
        pts = torch.tensor([[10.0, 0.5, 0.5], [11.0, 1.0, 0.8]])
        one = lambda n: LiftedPointReadout(base.head_features, ctx[:, n:n + 1], K[:, n:n + 1], T[:, n:n + 1],  # noqa
                                           (24, 32), head, False, GRID).parts(0, pts)[1]
        now, prev = one(0), one(1)
        a = torch.nn.functional.cosine_similarity(prev, now, dim=-1).clamp_min(0) ** 4
        want = (now + a[:, None] * prev) / (1 + a[:, None])
        got = mod.VisibilityWeightedReadout(base, torch.zeros(1, *GRID.shape), agreement_power=4.0,
                                            n_current=1).parts(0, pts)[1]
        assert torch.allclose(got, want, atol=1e-5)
        assert 0 < float(a.min()) and float(a.max()) < 1  # both views count, the previous one less
