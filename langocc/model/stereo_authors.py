"""Temporal stereo as BEVStereo4D computes it (BEVDet's ``LSSViewTransformerBEVStereo`` and its stereo depth net):
``model.stereo_cost: authors``, the ``paper`` preset's.

**Stereo features** are the backbone's stride-4 maps F [C4, H/4, W/4] (ResNet-50: the output of layer1, 256
channels), no projection. The frustum point x_k of stride-4 cell (i, j) at depth bin k (ego(t0),
:func:`langocc.model.lifting.frustum_points` at stride 4) is projected into the same camera one input keyframe
earlier (:func:`langocc.model.stereo.project_to_camera`: valid when in front of it and inside its image) and the
previous keyframe's maps F' are sampled there bilinearly, 0 where not valid. **The cost** is the sum of absolute
differences over all C4 channels, with a bias b for the points the previous camera does not see, and its softmax
over the bins, computed without gradient:

    e_k(i, j) = sum_c |F_c(i, j) - F'_c(x_k)|  +  b [x_k not valid],      b = ``INVALID_BIAS`` = 5

    q_k(i, j) = exp(-e_k) / sum_k' exp(-e_k')                              ([B, N, D, H/4, W/4])

(the channels go through ``F.grid_sample`` ``GROUP`` = 4 at a time, to bound the memory, as BEVDet does).

**Fusion into the depth net.** q is strided down to the lifting stride s by log2(s / 4) stages of
``Conv2d(D, D, 3, stride 2, padding 1) - BatchNorm2d(D)`` (Q), concatenated to the depth net's hidden features h
(its 3x3 conv-BN-ReLU over the neck maps), and the depth logits are

    logits = Conv1x1_{c -> D}(B3(B2(B1([h | Q(q)]))))

with B1..B3 torchvision ``BasicBlock`` s (B1 from c + D to c channels with a 1x1 convolution as its shortcut). The
keyframe without a previous one in the input (the oldest; every keyframe when the network is read with one input
keyframe) gets q = 0, as BEVDet gives a frame without a stereo reference a zero cost volume. The context channels
stay the depth net's own (its 1x1 conv over h).

With ``model.depth_net: camera_aware`` (the ``paper`` preset) h is the camera-aware net's depth-gated map x_d and
its ASPP (and DCN, when set) come between B3 and the 1x1 conv, as in BEVDet's stereo depth net
(:mod:`langocc.model.depth_net`). With ``model.stereo_reference_frame`` the oldest input keyframe only serves as
the reference of the next one (BEVDet's extra keyframe t-2), so every lifted keyframe gets a cost. Differences from
The cells and samples follow ``model.frustum_cells``: corner to corner with ``align_corners=True`` as BEVDet (the
``paper`` preset), or at the pixel centres with ``align_corners=False``. Which bins get b follows
``model.stereo_validity``: ``first_channel`` (the ``paper`` preset) is BEVDet's test, the last channel group's
first channel sampled (zero padding) as exactly 0, which also flags seen points whose post-ReLU feature is 0;
``projection`` flags the points behind the previous camera or outside its image and zeroes their samples.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.resnet import BasicBlock

from langocc.model.stereo import project_to_camera, sample_features

__all__ = ["INVALID_BIAS", "GROUP", "STEREO_VALIDITY", "STEREO_STRIDE", "sad_cost_probabilities", "BEVStereoDepth"]

INVALID_BIAS = 5.0
"""b: added to the cost of a bin whose point the previous camera does not see (BEVDet's ``bias=5.``)."""
STEREO_VALIDITY = ("projection", "first_channel")
"""``model.stereo_validity``: which bins get the bias b: those whose point the previous camera does not see (by its
projection) | BEVStereo's, those whose sample of the last channel group's first channel is exactly 0."""
GROUP = 4
"""Channels sampled per ``F.grid_sample`` call while the cost is summed (memory only; the sum is over all)."""
STEREO_STRIDE = 4
"""Stride of the stereo features and of the cost volume (the backbone's first level)."""


@torch.no_grad()
def sad_cost_probabilities(current: torch.Tensor, previous: torch.Tensor, points: torch.Tensor,
                           K_prev: torch.Tensor, T_prev: torch.Tensor, image_hw: tuple[int, int],
                           bias: float = INVALID_BIAS, group: int = GROUP, cells: str = "centres",
                           validity: str = "projection") -> torch.Tensor:
    """``q_k = softmax_k(-(sum_c |f_c - s_{k,c}| + b [not valid]))`` [B, N, D, h, w], float32, no gradient.

    current, previous: stereo features [B, N, C, h, w] of the current cameras and of the same cameras one keyframe
    earlier (K_prev [B, N, 3, 3] at ``image_hw``, T_prev [B, N, 4, 4] camera -> ego(t0)); points: the current
    cameras' frustum points [B, N, D, h, w, 3] at the features' cells, placed by ``cells`` (``model.frustum_cells``;
    module docstring). ``validity`` (``model.stereo_validity``): projection, ``not valid`` = behind the previous
    camera or outside its image, those samples 0; first_channel (BEVStereo's), zero-padded samples everywhere and
    ``not valid`` = the first channel of the last group sampled as exactly 0."""
    if validity not in STEREO_VALIDITY:
        raise ValueError(f"model.stereo_validity must be one of {', '.join(STEREO_VALIDITY)}, got {validity!r}")
    theirs = validity == "first_channel"
    grid, valid = project_to_camera(points, K_prev, T_prev, image_hw, cells, mask_outside=not theirs)
    B, N, C, h, w = current.shape
    cost = torch.zeros(B, N, points.shape[2], h, w, dtype=torch.float32, device=current.device)
    for c0 in range(0, C, group):
        # (B, N, g, D, h, w); BEVStereo's zero-padded samples, or ours with 0 where not valid
        s = sample_features(previous[:, :, c0 : c0 + group], grid, None if theirs else valid, cells)
        cost += (current[:, :, c0 : c0 + group, None].float() - s.float()).abs().sum(dim=2)
    if theirs:
        valid = s[:, :, 0] != 0  # the last group's first channel
    cost += bias * (~valid).float()
    return (-cost).softmax(dim=2)


class BEVStereoDepth(nn.Module):
    """The stereo depth branch (module docstring): Q, the three BasicBlocks and the 1x1 logit conv."""

    def __init__(self, hidden_channels: int, n_depth: int, feature_stride: int, tail: Optional[list] = None,
                 cells: str = "centres", validity: str = "projection"):
        """``tail``: the layers after B3 (default: the 1x1 logit conv alone; the camera-aware depth net puts its
        ASPP / DCN before it, :func:`langocc.model.depth_net.depth_tail`)."""
        super().__init__()
        stages = int(round(math.log2(feature_stride / STEREO_STRIDE))) if feature_stride >= STEREO_STRIDE else -1
        if stages < 0 or STEREO_STRIDE * 2 ** stages != feature_stride:
            raise ValueError(f"model.stereo_cost authors needs a lifting stride of 4 x 2^n (4, 8, 16, 32), got "
                             f"{feature_stride}")
        D, c = n_depth, hidden_channels
        layers: list[nn.Module] = []
        for _ in range(stages):
            layers += [nn.Conv2d(D, D, 3, stride=2, padding=1), nn.BatchNorm2d(D)]
        self.cost_net = nn.Sequential(*layers)
        self.depth_conv = nn.Sequential(BasicBlock(c + D, c, downsample=nn.Conv2d(c + D, c, 1)), BasicBlock(c, c),
                                        BasicBlock(c, c), *(tail if tail is not None else [nn.Conv2d(c, D, 1)]))
        if validity not in STEREO_VALIDITY:
            raise ValueError(f"model.stereo_validity must be one of {', '.join(STEREO_VALIDITY)}, got {validity!r}")
        self.n_depth, self.cells, self.validity = D, cells, validity

    def probabilities(self, stereo: torch.Tensor, points: Optional[torch.Tensor], K: Optional[torch.Tensor],
                      T_ego_cam: Optional[torch.Tensor], image_hw: tuple[int, int], n_frames: int, batch: int
                      ) -> torch.Tensor:
        """q [B N, D, h4, w4] of :meth:`forward` (0 for the oldest keyframe, or without ``points``)."""
        BN, _, h4, w4 = stereo.shape
        B, N, D = batch, BN // batch, self.n_depth
        q = torch.zeros(B, N, D, h4, w4, dtype=torch.float32, device=stereo.device)
        if n_frames >= 2 and points is not None:
            M = N // n_frames  # cameras per keyframe
            f = stereo.view(B, N, -1, h4, w4)
            q[:, : N - M] = sad_cost_probabilities(f[:, : N - M], f[:, M:], points, K[:, M:], T_ego_cam[:, M:],
                                                   image_hw, cells=self.cells, validity=self.validity)
        return q.flatten(0, 1)

    def logits(self, hidden: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Depth logits [B N, D, h, w] of hidden features [B N, c, h, w] and probabilities q [B N, D, h4, w4]: Q,
        the three BasicBlocks and the logit conv."""
        h, w = hidden.shape[-2:]
        cost = self.cost_net(q.to(hidden.dtype))
        if cost.shape[-2:] != (h, w):  # an input size that is no multiple of the backbone's strides
            cost = F.interpolate(cost, size=(h, w), mode="bilinear", align_corners=False)
        return self.depth_conv(torch.cat([hidden, cost], dim=1))

    def forward(self, hidden: torch.Tensor, stereo: torch.Tensor, points: Optional[torch.Tensor],
                K: Optional[torch.Tensor], T_ego_cam: Optional[torch.Tensor], image_hw: tuple[int, int],
                n_frames: int, batch: int) -> torch.Tensor:
        """Depth logits [B, N, D, h, w] from the depth net's hidden features [B N, c, h, w] and the stride-4
        stereo features [B N, C4, h4, w4] of ``n_frames`` keyframes (the N / F cameras of keyframe t first, then
        t-1's, ...; camera n of keyframe f is matched with camera n of keyframe f + 1). ``points``: the frustum
        points [B, N - N / F, D, h4, w4, 3] of all cameras but the oldest keyframe's, at the stride-4 cells (None,
        or ``n_frames`` 1: a zero cost volume everywhere)."""
        BN, _, h, w = hidden.shape
        q = self.probabilities(stereo, points, K, T_ego_cam, image_hw, n_frames, batch)
        return self.logits(hidden, q).view(batch, BN // batch, self.n_depth, h, w)
