import pytest
import torch

from langocc.losses import region_balance_weights
from langocc.pipeline.train.region_weights import RegionWeightCache


def _maps(seed, B=2, N=3):
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(B, N, 4, 3, 5, generator=g)
    m[:, :, :, 0, 0] = 0.0  # a zero teacher cell
    return m.round()  # ties between cells: several regions of more than one cell


def test_cache_returns_each_keyframes_weights_in_flatten_order_and_keeps_them():
    cache = RegionWeightCache(0.9)
    m = _maps(0)
    w = cache(["a", "b"], m)
    assert torch.equal(w, region_balance_weights(m.flatten(0, 1), 0.9))
    assert len(cache) == 2 and cache.hits == 0 and cache.bytes == 2 * 3 * 15 * 4
    # a later visit of "b" (first in the batch now) gets its kept weights, whatever maps are passed
    other = _maps(1)
    w2 = cache(["b", "c"], other)
    assert cache.hits == 1 and len(cache) == 3
    assert torch.equal(w2[:3], w[3:]) and torch.equal(w2[3:], region_balance_weights(other[1], 0.9))


def test_cache_stops_keeping_at_its_byte_budget_but_still_answers():
    cache = RegionWeightCache(0.9, max_bytes=3 * 15 * 4)  # one keyframe's worth
    m = _maps(2)
    assert torch.equal(cache(["a", "b"], m), region_balance_weights(m.flatten(0, 1), 0.9))
    assert len(cache) == 1 and cache(["b"], m[1:]).shape == (3, 15) and cache.hits == 0


def test_cache_refuses_bad_input():
    with pytest.raises(ValueError, match="cosine threshold"):
        RegionWeightCache(0.0)
    with pytest.raises(ValueError, match=r"\[B, N, L, h, w\] for 3 tokens"):
        RegionWeightCache(0.9)(["a", "b", "c"], _maps(0))
