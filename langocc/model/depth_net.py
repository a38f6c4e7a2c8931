"""The camera-aware depth net of BEVDepth, as BEVStereo4D (the authors' encoder) uses it: ``model.depth_net:
camera_aware``.

**Camera parameters.** Each input camera is described by 27 numbers (BEVDet's ``get_mlp_input`` layout):

    m = [fx, fy, cx, cy,  A00, A01, A02, A10, A11, A12,  F00, F01, F10, F11, F22,  T[0, 0:4], T[1, 0:4], T[2, 0:4]]

with K the intrinsics of the image before augmentation (here: at the cache's image size), A the 2D affine from that
image to the network input (IDA and the network's resize; ``A K`` are the intrinsics the lifting uses), F the BEV
flip and T the camera -> ego(t0) pose before the flip. The cameras of earlier input keyframes take the pose of the
same camera of the current keyframe, as BEVStereo4D passes ``sensor2keyegos[0]`` for every frame.

**The net** (``h``: the lifting-stride neck map of one camera, c channels):

    x = ReLU(BN(Conv3x3(h)))                                    (the reduce conv)
    m' = BN1d(m)
    x_d = x * sigmoid(SE_d(MLP_d(m'))),   x_c = x * sigmoid(SE_c(MLP_c(m')))
    context = Conv1x1(x_c)                                      (C lifted channels)
    logits  = Conv1x1(DCN(ASPP(B3(B2(B1(x_d))))))               (D bins; with BEVStereo's cost, B1 takes [x_d | Q(q)])

``MLP(m) = W2 ReLU(W1 m)`` (27 -> c -> c), ``SE(v) = W_e ReLU(W_r v)`` (1x1 convs c -> c), B1..B3 torchvision
``BasicBlock`` s, ASPP the DeepLab pyramid (1x1 and 3x3 at dilations 6, 12, 18, plus the image-pooled branch, each
``model.depth_aspp_channels`` wide, fused by a 1x1 conv back to c; 0 = none) and DCN an optional 3x3 deformable
convolution (torchvision, 4 groups, offsets from a zero-initialised 3x3 conv; ``model.depth_dcn``). The authors'
configuration (BEVDet's stereo ``depthnet_cfg``): ASPP 96 channels wide, no DCN.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.resnet import BasicBlock
from torchvision.ops import DeformConv2d

DEPTH_NETS = ("plain", "camera_aware")
"""``model.depth_net``: conv-BN-ReLU and a 1x1 conv | BEVDepth's camera-aware net (module docstring)."""
N_CAMERA_PARAMS = 27

__all__ = ["DEPTH_NETS", "N_CAMERA_PARAMS", "camera_parameters", "camera_parameters_of_inputs", "SELayer",
           "ASPP", "DeformableConv", "CameraAwareDepthNet"]


def camera_parameters(K: torch.Tensor, A: torch.Tensor, F_bda: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """``m`` [..., 27] of the module docstring from K, A [..., 3, 3], F [..., 3, 3] and T [..., 4, 4] (broadcast
    over the leading dimensions)."""
    lead = torch.broadcast_shapes(K.shape[:-2], A.shape[:-2], F_bda.shape[:-2], T.shape[:-2])
    K, A, F_bda, T = (t.expand(*lead, *t.shape[-2:]) for t in (K, A, F_bda, T))
    cols = [K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2],
            A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 1, 0], A[..., 1, 1], A[..., 1, 2],
            F_bda[..., 0, 0], F_bda[..., 0, 1], F_bda[..., 1, 0], F_bda[..., 1, 1], F_bda[..., 2, 2]]
    return torch.cat([torch.stack(cols, dim=-1), T[..., :3, :].reshape(*lead, 12)], dim=-1)


def camera_parameters_of_inputs(K_net: torch.Tensor, T_ego_cam: torch.Tensor, n_frames: int,
                                A: Optional[torch.Tensor] = None, bda: Optional[torch.Tensor] = None
                                ) -> torch.Tensor:
    """``m`` [B, N, 27] of the network's input cameras: K_net [B, N, 3, 3] the intrinsics at the network input
    (``A K``), T_ego_cam [B, N, 4, 4] after the BEV flip, ``A`` [B, N, 3, 3] the affine from the un-augmented image
    to the network input (None: identity) and ``bda`` [B, 3, 3] the flip (None: identity). The cameras of the
    keyframes after the first N / ``n_frames`` take the current keyframe's poses (module docstring). In the dtype
    of K_net, also under autocast."""
    B, N = K_net.shape[:2]
    with torch.autocast(device_type=K_net.device.type, enabled=False):
        eye = torch.eye(3, dtype=K_net.dtype, device=K_net.device)
        A = eye.expand(B, N, 3, 3) if A is None else A.to(K_net.dtype)
        F_bda = eye.expand(B, 3, 3) if bda is None else bda.to(K_net.dtype)
        K = torch.linalg.solve(A, K_net)  # A K = K_net
        flip = torch.eye(4, dtype=K_net.dtype, device=K_net.device).repeat(B, 1, 1)
        flip[:, :3, :3] = F_bda  # F is its own inverse: the pose before the flip is diag(F, 1) T
        T = flip[:, None] @ T_ego_cam.to(K_net.dtype)
        M = N // n_frames
        T = T[:, :M].repeat(1, n_frames, 1, 1)
        return camera_parameters(K, A, F_bda[:, None], T)


class SELayer(nn.Module):
    """``x * sigmoid(W_e ReLU(W_r v))``: a channel gate from a vector v [B', c, 1, 1] (BEVDepth's SE layer)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, channels, 1)
        self.conv_expand = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return x * self.conv_expand(F.relu(self.conv_reduce(v))).sigmoid()


class ASPP(nn.Module):
    """DeepLab's atrous spatial pyramid: ``Dropout(ReLU(BN(W [b_1 | b_6 | b_12 | b_18 | pool])))`` with each branch
    ``ReLU(BN(conv))`` (1x1, then 3x3 at dilations 6, 12, 18; pool: global average, 1x1 conv, broadcast back) of
    ``mid`` channels and W a 1x1 conv back to ``channels``. Convs kaiming-normal initialised, as BEVDepth's."""

    DILATIONS = (1, 6, 12, 18)

    def __init__(self, channels: int, mid: int, dropout: float = 0.5):
        super().__init__()

        def branch(k: int, d: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(channels, mid, k, padding=0 if k == 1 else d, dilation=d, bias=False),
                                 nn.BatchNorm2d(mid), nn.ReLU(inplace=True))

        self.branches = nn.ModuleList([branch(1 if d == 1 else 3, d) for d in self.DILATIONS])
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(channels, mid, 1, bias=False),
                                  nn.BatchNorm2d(mid), nn.ReLU(inplace=True))
        self.project = nn.Sequential(nn.Conv2d(mid * (len(self.DILATIONS) + 1), channels, 1, bias=False),
                                     nn.BatchNorm2d(channels), nn.ReLU(inplace=True), nn.Dropout(dropout))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.pool(x).expand(-1, -1, *x.shape[-2:])
        return self.project(torch.cat([b(x) for b in self.branches] + [pooled], dim=1))


class DeformableConv(nn.Module):
    """A 3x3 deformable convolution (torchvision ``DeformConv2d``, ``groups`` groups, no bias) whose offsets come
    from a zero-initialised 3x3 conv, so it starts as the plain convolution (mmcv's ``DeformConv2dPack``)."""

    def __init__(self, channels: int, groups: int = 4):
        super().__init__()
        self.conv_offset = nn.Conv2d(channels, 2 * 3 * 3, 3, padding=1)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)
        self.conv = DeformConv2d(channels, channels, 3, padding=1, groups=groups, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x, self.conv_offset(x).to(x.dtype))


def depth_tail(channels: int, n_depth: int, aspp_channels: int, dcn: bool) -> list[nn.Module]:
    """The layers after the BasicBlocks: ASPP (``aspp_channels`` > 0), DCN (``dcn``) and the 1x1 logit conv."""
    layers: list[nn.Module] = []
    if aspp_channels > 0:
        layers.append(ASPP(channels, aspp_channels))
    if dcn:
        layers.append(DeformableConv(channels))
    layers.append(nn.Conv2d(channels, n_depth, 1))
    return layers


class CameraAwareDepthNet(nn.Module):
    """The net of the module docstring. :meth:`gated` gives (x_d, context); :meth:`forward` the monocular logits
    and the context. With BEVStereo's cost (``stereo``) the logit layers live in the stereo branch
    (:class:`~langocc.model.stereo_authors.BEVStereoDepth`) and ``depth_conv`` is None."""

    def __init__(self, in_channels: int, mid_channels: int, context_channels: int, n_depth: int, *,
                 aspp_channels: int = 96, dcn: bool = False, stereo: bool = False):
        super().__init__()
        c = mid_channels
        self.reduce_conv = nn.Sequential(nn.Conv2d(in_channels, c, 3, padding=1), nn.BatchNorm2d(c),
                                         nn.ReLU(inplace=True))
        self.context_conv = nn.Conv2d(c, context_channels, 1)
        self.bn = nn.BatchNorm1d(N_CAMERA_PARAMS)
        self.depth_mlp = nn.Sequential(nn.Linear(N_CAMERA_PARAMS, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.depth_se = SELayer(c)
        self.context_mlp = nn.Sequential(nn.Linear(N_CAMERA_PARAMS, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.context_se = SELayer(c)
        self.depth_conv = None
        if not stereo:  # the layers created after it draw the same initial weights with BEVStereo's branch instead
            with torch.random.fork_rng(devices=[]):
                self.depth_conv = nn.Sequential(BasicBlock(c, c), BasicBlock(c, c), BasicBlock(c, c),
                                                *depth_tail(c, n_depth, aspp_channels, dcn))

    def gated(self, x: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B', c_in, h, w], params [B', 27] -> (x_d [B', c, h, w], context [B', C, h, w])."""
        x = self.reduce_conv(x)
        m = self.bn(params.to(self.bn.weight.dtype))
        context = self.context_conv(self.context_se(x, self.context_mlp(m).to(x.dtype)[..., None, None]))
        x_d = self.depth_se(x, self.depth_mlp(m).to(x.dtype)[..., None, None])
        return x_d, context

    def forward(self, x: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B', c_in, h, w], params [B', 27] -> (logits [B', D, h, w], context [B', C, h, w])."""
        if self.depth_conv is None:
            raise ValueError("this depth net feeds BEVStereo's depth branch: use gated()")
        x_d, context = self.gated(x, params)
        return self.depth_conv(x_d), context
