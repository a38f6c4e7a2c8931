"""FPN-style neck: lateral 1x1 convs, top-down upsample-and-add, one output map at the lifting stride."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["FPNNeck"]


class FPNNeck(nn.Module):
    """Fuse backbone levels with stride >= ``out_stride`` top-down into one map [B', out_channels, h, w].

    ``p_top = lat(c_top)``; ``p_l = lat(c_l) + up(p_{l+1})``; output ``smooth(p_out_stride)`` (3x3 conv, BN, ReLU).
    """

    def __init__(self, in_channels: tuple[int, ...], strides: tuple[int, ...], out_channels: int, out_stride: int):
        super().__init__()
        if out_stride not in strides:
            raise ValueError(f"feature_stride {out_stride} must be one of the backbone strides {strides}")
        self.first = strides.index(out_stride)
        used = in_channels[self.first:]
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in used)
        self.smooth = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        feats = feats[self.first:]
        p = self.lateral[-1](feats[-1])
        for lat, c in zip(reversed(self.lateral[:-1]), reversed(feats[:-1])):
            p = lat(c) + F.interpolate(p, size=c.shape[-2:], mode="bilinear", align_corners=False)
        return self.smooth(p)
