"""3D CNN decoder: residual 3D stages at strides 1, 2, 4, ... fused FPN-style back to full resolution.

Mirrors the authors' CustomResNet3D ([1, 2, 4] blocks, widths [32, 64, 128]) + LSSFPN3D + a final Conv3d:
stage s has ``blocks[s]`` basic residual blocks of width ``channels[s]`` (the first with stride 2 for s > 0);
all stage outputs are trilinearly resized to the input grid, concatenated, fused by a 1x1x1 conv to
``channels[0]`` (LSSFPN3D) and lifted by a 3x3x3 conv to ``out_channels`` (the authors' final Conv3d). Works for any grid shape (odd sizes included).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ResBlock3D", "Decoder3D", "stage_blocks"]


def stage_blocks(n_stages: int) -> list[int]:
    """Blocks per stage: 1, 2, 4, ... (the authors' [1, 2, 4] for three stages)."""
    return [2 ** i for i in range(n_stages)]


class ResBlock3D(nn.Module):
    """Basic 3D residual block: conv-BN-ReLU-conv-BN + (projected) identity, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm3d(c_out)
        self.conv2 = nn.Conv3d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm3d(c_out)
        self.skip = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv3d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm3d(c_out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.skip(x), inplace=True)


class Decoder3D(nn.Module):
    """``forward([B, c_in, X, Y, Z]) -> [B, out_channels, X, Y, Z]``."""

    def __init__(self, c_in: int, channels: tuple[int, ...], out_channels: int):
        super().__init__()
        if len(channels) < 1:
            raise ValueError("decoder_channels needs at least one stage")
        stages, c_prev = [], c_in
        for s, (c, n) in enumerate(zip(channels, stage_blocks(len(channels)))):
            blocks = [ResBlock3D(c_prev, c, stride=1 if s == 0 else 2)]
            blocks += [ResBlock3D(c, c) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            c_prev = c
        self.stages = nn.ModuleList(stages)
        c0 = channels[0]
        self.fuse = nn.Sequential(nn.Conv3d(sum(channels), c0, 1, bias=False), nn.BatchNorm3d(c0), nn.ReLU(inplace=True))
        self.out = nn.Sequential(
            nn.Conv3d(c0, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-3:]
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x if x.shape[-3:] == size else F.interpolate(x, size=size, mode="trilinear", align_corners=False))
        return self.out(self.fuse(torch.cat(feats, dim=1)))
