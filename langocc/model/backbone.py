"""Image backbone: a torchvision ResNet returning its stride-4/8/16/32 feature maps (``model.feature_stride`` picks
which of them the neck fuses: the levels at and above it).

ImageNet weights are used only when torchvision's checkpoint file is already on disk (``torch.hub.get_dir()/
checkpoints``); nothing is ever downloaded. Otherwise the network starts from random init and a warning is logged.
"""
from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn as nn
import torchvision

log = logging.getLogger(__name__)

__all__ = ["ResNetBackbone", "BACKBONES"]

#: torchvision ResNet name -> (weights enum name, channels of stages 1..4 = strides 4, 8, 16, 32)
BACKBONES: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("ResNet18_Weights", (64, 128, 256, 512)),
    "resnet34": ("ResNet34_Weights", (64, 128, 256, 512)),
    "resnet50": ("ResNet50_Weights", (256, 512, 1024, 2048)),
    "resnet101": ("ResNet101_Weights", (256, 512, 1024, 2048)),
}


def _local_imagenet_state(name: str):
    """State dict of the ImageNet checkpoint if torchvision's file is cached locally, else None."""
    weights = getattr(torchvision.models, BACKBONES[name][0]).IMAGENET1K_V1
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
    if not path.is_file():
        return None, path
    return torch.load(path, map_location="cpu", weights_only=True), path


class ResNetBackbone(nn.Module):
    """``forward(x [B', 3, H, W] normalised) -> [c2 (stride 4), c3 (stride 8), c4 (stride 16), c5 (stride 32)]``."""

    def __init__(self, name: str = "resnet50", pretrained: bool = True):
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"unknown backbone {name!r} (known: {', '.join(BACKBONES)})")
        net = getattr(torchvision.models, name)(weights=None)
        self.pretrained_loaded = False
        if pretrained:
            state, path = _local_imagenet_state(name)
            if state is None:
                log.warning("ImageNet weights for %s not found at %s; starting from random init", name, path)
            else:
                net.load_state_dict(state)
                self.pretrained_loaded = True
                log.info("loaded ImageNet weights for %s from %s", name, path)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4
        self.out_channels = BACKBONES[name][1]
        self.strides = (4, 8, 16, 32)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        c2 = self.layer1(self.stem(x))
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c2, c3, c4, c5]
