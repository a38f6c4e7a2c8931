"""The region-balanced 2D loss's cell weights, computed once per keyframe (``loss.image_distill_balance`` > 0).

:func:`langocc.losses.region_balance_weights` depends on a keyframe's teacher maps alone and costs an hw x hw
similarity matrix per camera (``N * (hw)^2 * L`` multiply-adds): on two CPU cores 32 ms of a 434 ms 2D step, which
keeping them makes 1.14x faster (``benchmarks/bench_image_step.py``, docs/training.md). Without image augmentation a keyframe's maps are the same at every visit,
so :class:`RegionWeightCache` keeps its weights after the first (float32, ``N * hw * 4`` bytes: 34 KB for six
28 x 50 maps) until ``max_bytes`` are held, and computes the rest at each visit. With IDA the maps are warped
anew at each draw and the trainer does not use it.
"""
from __future__ import annotations

from typing import Sequence

import torch

from langocc.losses import region_balance_weights

DEFAULT_MAX_BYTES = 512 * 2 ** 20
"""At most this many bytes of weights are kept: about 16 000 keyframes of six 28 x 50 maps (nuScenes has 28 130
train keyframes; the rest are computed at each visit)."""


class RegionWeightCache:
    """``cache(tokens, maps)``: the weights of ``maps`` [B, N, L, h, w] (teacher maps of keyframes ``tokens``) for
    ``balance``, [B * N, h * w] on ``maps``' device, in the order of ``maps.flatten(0, 1)``; a keyframe's weights
    come from its first visit. The caller vouches that a token's maps do not change between visits."""

    def __init__(self, balance: float, max_bytes: int = DEFAULT_MAX_BYTES):
        if not 0.0 < balance <= 1.0:
            raise ValueError(f"balance must be a cosine threshold in (0, 1], got {balance}")
        self.balance = float(balance)
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = 0
        self._weights: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self._weights)

    def __call__(self, tokens: Sequence[str], maps: torch.Tensor) -> torch.Tensor:
        if maps.ndim != 5 or len(tokens) != maps.shape[0]:
            raise ValueError(f"maps must be [B, N, L, h, w] for {len(tokens)} tokens, got {tuple(maps.shape)}")
        out = []
        for token, m in zip(tokens, maps):
            w = self._weights.get(token)
            if w is None:
                w = region_balance_weights(m, self.balance).cpu()
                if self.bytes + w.numel() * w.element_size() <= self.max_bytes:
                    self._weights[token] = w
                    self.bytes += w.numel() * w.element_size()
            else:
                self.hits += 1
            out.append(w)
        return torch.cat(out).to(maps.device)
