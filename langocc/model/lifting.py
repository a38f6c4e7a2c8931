"""2D-to-3D lifting (Lift-Splat-Shoot depth distribution x context, pooled into a 3D voxel grid).

For every camera n, feature-map cell (i, j) and depth bin k the network predicts a depth probability
``p[k]`` (softmax over the D bins) and a context vector ``c`` (C channels). The cell's frustum point

    x_cam = d_k K^-1 [u_j, v_i, 1]^T,   x_ego = T_ego_cam x_cam,

(``u_j = (j + 0.5) W / w - 0.5``, ``v_i = (i + 0.5) H / h - 0.5``: the cell centre in image pixels,
``d_k = d_min + k step`` the bin's z-depth) falls into voxel ``v = floor((x_ego - min) / voxel_size)``, and

    V_f[v] = sum over all (n, i, j, k) falling into v of p[k] c        (collapse_z off: a full X x Y x Z grid).

Pooling is a single scatter-add (:func:`pool_frustum_to_voxels`, via the fused ``weighted_voxel_sum`` of the
renderer) over precomputed flat voxel indices: no Python loop over points and no (points x C) temporary.

With ``model.temporal_stereo`` the depth of every input keyframe but the oldest is informed by a cost volume against
the same cameras one keyframe earlier: ``model.stereo_cost`` correlation refines the logits, ``p = softmax(mono +
R(cost))`` (:mod:`langocc.model.stereo`); authors computes BEVStereo's cost on the backbone's stride-4 maps and
feeds it to the depth net (:mod:`langocc.model.stereo_authors`). ``model.depth_net: camera_aware`` replaces the
plain per-camera net by BEVDepth's camera-aware one (:mod:`langocc.model.depth_net`), which reads each camera's
27 parameters.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn as nn

from langocc.config import GridConfig, ModelConfig
from langocc.model.backbone import build_backbone
from langocc.model.depth_net import DEPTH_NETS, CameraAwareDepthNet, depth_tail
from langocc.model.neck import FPNNeck
from langocc.model.stereo import TemporalStereo
from langocc.model.stereo_authors import STEREO_STRIDE, BEVStereoDepth
from langocc.rendering.fast import weighted_voxel_sum

STEREO_COSTS = ("correlation", "authors")
"""``model.stereo_cost``: the group-wise correlation refining the logits | BEVStereo's cost into the depth net."""
TEMPORAL_FUSIONS = ("mean", "concat")
"""``model.temporal_fusion``: the F keyframes' volumes averaged (C channels) | BEVDet4D's concatenation of the current
volume with the previous keyframes' (2C channels, the previous ones without gradient)."""

FRUSTUM_CELLS = ("centres", "corners")
"""``model.frustum_cells``: feature cells at the centres of the pixels they cover | BEVDet's corner-to-corner
spread (:func:`cell_pixels`)."""

__all__ = ["FRUSTUM_CELLS", "STEREO_COSTS", "TEMPORAL_FUSIONS", "cell_pixels", "depth_bin_centres", "frustum_points",
           "frustum_voxel_index", "pool_frustum_to_voxels", "LSSEncoder"]


def depth_bin_centres(depth_bins: tuple[float, float, float]) -> torch.Tensor:
    """``d_k = d_min + k step`` for k = 0..D-1, D = round((d_max - d_min) / step) (88 bins for (1, 45, 0.5))."""
    d_min, d_max, step = depth_bins
    n = int(round((d_max - d_min) / step))
    if n < 1:
        raise ValueError(f"depth_bins {depth_bins} give no bins")
    return d_min + step * torch.arange(n, dtype=torch.float32)


def cell_pixels(n_cells: int, n_pixels: int, cells: str = "centres", device=None) -> torch.Tensor:
    """Pixel coordinate of each of ``n_cells`` feature cells along an image side of ``n_pixels`` (float32):

        centres:  p_j = (j + 1/2) n_pixels / n_cells - 1/2     (the centre of the pixels cell j covers)
        corners:  p_j = j (n_pixels - 1) / (n_cells - 1)       (BEVDet's ``linspace(0, W - 1, w)``; 0 for one cell)
    """
    j = torch.arange(n_cells, device=device, dtype=torch.float32)
    if cells == "centres":
        return (j + 0.5) * (n_pixels / n_cells) - 0.5
    if cells == "corners":
        return torch.linspace(0.0, float(n_pixels - 1), n_cells, device=device) if n_cells > 1 else j
    raise ValueError(f"model.frustum_cells must be one of {', '.join(FRUSTUM_CELLS)}, got {cells!r}")


@torch.no_grad()
def frustum_points(K: torch.Tensor, T_ego_cam: torch.Tensor, image_hw: tuple[int, int], feat_hw: tuple[int, int],
                   depths: torch.Tensor, cells: str = "centres") -> torch.Tensor:
    """Ego-frame points of every (camera, depth bin, feature cell): [B, N, D, h, w, 3].

    K: [B, N, 3, 3] at image size ``image_hw``; T_ego_cam: [B, N, 4, 4]; depths: [D] z-depths (m); ``cells``: where
    the cells sit in the image (:func:`cell_pixels`, ``model.frustum_cells``). float32, also under autocast (its
    bf16 matmuls would move the paper's points by up to 0.3 m).
    """
    H, W = image_hw
    h, w = feat_hw
    dev = K.device
    with torch.autocast(device_type=dev.type, enabled=False):
        u = cell_pixels(w, W, cells, dev)
        v = cell_pixels(h, H, cells, dev)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1).reshape(-1, 3)  # (h w, 3)
        K_inv = torch.linalg.inv(K.float())  # (B, N, 3, 3)
        R = T_ego_cam[..., :3, :3].float()
        t = T_ego_cam[..., :3, 3].float()
        rays = torch.einsum("bnij,pj->bnpi", R @ K_inv, pix)  # (B, N, hw, 3), z-depth 1 in camera frame
        pts = t[:, :, None, None, :] + depths.to(dev).float()[None, None, :, None, None] * rays[:, :, None, :, :]
    return pts.reshape(*K.shape[:2], depths.numel(), h, w, 3)


@torch.no_grad()
def frustum_voxel_index(points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat voxel index ``(i Y + j) Z + k`` of points [..., 3] and a bool mask of the points inside the grid."""
    lo = torch.tensor(grid.bounds[:3], device=points.device, dtype=points.dtype)
    vs = torch.tensor(grid.voxel_size, device=points.device, dtype=points.dtype)
    sizes = torch.tensor(grid.shape, device=points.device)
    ijk = torch.floor((points - lo) / vs).long()
    valid = ((ijk >= 0) & (ijk < sizes)).all(dim=-1)
    ijk = torch.where(valid[..., None], ijk, torch.zeros_like(ijk))
    X, Y, Z = grid.shape
    return (ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2], valid


def pool_frustum_to_voxels(depth_prob: torch.Tensor, context: torch.Tensor, points: torch.Tensor,
                           grid: GridConfig) -> torch.Tensor:
    """Sum-pool ``depth_prob[b,n,k,i,j] * context[b,n,:,i,j]`` into voxels: [B, C, X, Y, Z].

    depth_prob: [B, N, D, h, w]; context: [B, N, C, h, w]; points: [B, N, D, h, w, 3] (ego frame).
    The returned volume is a channels-last tensor viewed as [B, C, X, Y, Z]. Differentiable in both inputs.
    """
    B, N, D, h, w = depth_prob.shape
    C = context.shape[2]
    V = grid.shape[0] * grid.shape[1] * grid.shape[2]
    with torch.no_grad():
        vox, valid = frustum_voxel_index(points, grid)  # (B, N, D, h, w)
        b_idx = torch.arange(B, device=vox.device).view(B, 1, 1, 1, 1)
        n_idx = torch.arange(N, device=vox.device).view(1, N, 1, 1, 1)
        pix = torch.arange(h * w, device=vox.device).view(1, 1, 1, h, w)
        ctx_row = (b_idx * N + n_idx) * (h * w) + pix  # row of the cell in context rows [(B N h w), C]
        flat_valid = valid.reshape(-1).nonzero().squeeze(1)
        out_row = (b_idx * V + vox).reshape(-1)[flat_valid]
        ctx_row = ctx_row.expand(B, N, D, h, w).reshape(-1)[flat_valid]
    ctx_rows = context.permute(0, 1, 3, 4, 2).reshape(B * N * h * w, C)
    coef = depth_prob.reshape(-1)[flat_valid]
    pooled = weighted_voxel_sum(coef, out_row, ctx_row, ctx_rows, B * V)  # (B V, C)
    X, Y, Z = grid.shape
    return pooled.view(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)


class LSSEncoder(nn.Module):
    """Image backbone + FPN neck + LSS depth/context head + voxel pooling (BEVDet/BEVStereo-style).

    Images go in in [0, 1] (the backbone applies its own normalisation); the per-camera head after the neck is
    ``3x3 conv-BN-ReLU -> 1x1 conv`` with D depth logits and C = ``model.lift_channels`` context channels (with
    ``model.stereo_cost: authors`` the 1x1 conv gives the context only and the stereo branch the logits)."""

    def __init__(self, model: ModelConfig, grid: GridConfig):
        super().__init__()
        self.grid = grid
        self.backbone = build_backbone(model.backbone, model.pretrained, model.backbone_weights)
        self.neck = FPNNeck(self.backbone.out_channels, self.backbone.strides, model.neck_channels, model.feature_stride)
        self.register_buffer("depths", depth_bin_centres(model.depth_bins), persistent=False)
        self.n_depth = int(self.depths.numel())
        c = model.neck_channels
        if model.stereo_cost not in STEREO_COSTS:
            raise ValueError(f"model.stereo_cost must be one of {', '.join(STEREO_COSTS)}, got {model.stereo_cost!r}")
        self.authors_stereo = bool(model.temporal_stereo and model.stereo_cost == "authors")
        if model.temporal_fusion not in TEMPORAL_FUSIONS:
            raise ValueError(f"model.temporal_fusion must be one of {', '.join(TEMPORAL_FUSIONS)}, got "
                             f"{model.temporal_fusion!r}")
        self.concat = model.temporal_fusion == "concat"
        self.reference_frame = bool(model.stereo_reference_frame)
        if model.frustum_cells not in FRUSTUM_CELLS:
            raise ValueError(f"model.frustum_cells must be one of {', '.join(FRUSTUM_CELLS)}, got "
                             f"{model.frustum_cells!r}")
        self.cells = model.frustum_cells
        self.lift_channels = model.lift_channels  # C of the context maps
        self.out_channels = model.lift_channels * (2 if self.concat else 1)  # C of the volume handed on
        if model.depth_net not in DEPTH_NETS:
            raise ValueError(f"model.depth_net must be one of {', '.join(DEPTH_NETS)}, got {model.depth_net!r}")
        self.camera_aware = model.depth_net == "camera_aware"
        if self.camera_aware:  # BEVDepth's net; with BEVStereo's cost its ASPP / DCN and logit conv follow the
            # stereo branch's BasicBlocks
            self.depth_net = CameraAwareDepthNet(c, c, model.lift_channels, self.n_depth,
                                                 aspp_channels=model.depth_aspp_channels, dcn=model.depth_dcn,
                                                 stereo=self.authors_stereo)
        else:
            conv = nn.Conv2d(c, c, 3, padding=1, bias=False)  # created first: the initial weights of the mono net
            head = nn.Conv2d(c, self.n_depth + model.lift_channels, 1)
            if self.authors_stereo:  # the stereo branch gives the depth logits: keep the 1x1 conv's context rows
                with torch.random.fork_rng(devices=[]), torch.no_grad():
                    context_head = nn.Conv2d(c, model.lift_channels, 1)
                    context_head.weight.copy_(head.weight[self.n_depth:])
                    context_head.bias.copy_(head.bias[self.n_depth:])
                head = context_head
            self.depth_net = nn.Sequential(conv, nn.BatchNorm2d(c), nn.ReLU(inplace=True), head)
        self.stereo = None
        if model.temporal_stereo:
            with torch.random.fork_rng(devices=[]):  # the other layers' initial weights stay those without stereo
                tail = (depth_tail(c, self.n_depth, model.depth_aspp_channels, model.depth_dcn)
                        if self.camera_aware and self.authors_stereo else None)
                self.stereo = (BEVStereoDepth(c, self.n_depth, model.feature_stride, tail=tail, cells=self.cells,
                                              validity=model.stereo_validity)
                               if self.authors_stereo else TemporalStereo(c, cells=self.cells))

    def by_keyframe(self, fn: Callable, *inputs, batch: int, n_frames: int):
        """``fn(*inputs)`` for inputs whose first dimension is B N (tensors, or lists of them), B = ``batch``, the N
        cameras of ``n_frames`` keyframes (keyframe t's first). With ``model.temporal_fusion: concat`` and several
        keyframes, as BEVDet4D: ``fn`` runs on one keyframe's cameras at a time (its own batch-norm batch), the
        oldest first, and on the earlier keyframes without gradient; the outputs (a tensor, or a tuple / list of
        them, first dimension B M) are put back in the input's order. Otherwise ``fn`` over all at once."""
        if not (self.concat and n_frames > 1):
            return fn(*inputs)

        def part(x, f):
            if isinstance(x, (list, tuple)):
                return type(x)(part(y, f) for y in x)
            return x.view(batch, n_frames, -1, *x.shape[1:])[:, f].flatten(0, 1)

        outs = [None] * n_frames
        for f in reversed(range(n_frames)):
            with torch.set_grad_enabled(torch.is_grad_enabled() and f == 0):
                outs[f] = fn(*(part(x, f) for x in inputs))

        def join(parts):
            if isinstance(parts[0], (list, tuple)):
                return type(parts[0])(join([p[i] for p in parts]) for i in range(len(parts[0])))
            return torch.stack([p.view(batch, -1, *p.shape[1:]) for p in parts], dim=1).flatten(0, 2)

        return join(outs)

    def backbone_levels(self, images: torch.Tensor, n_frames: int = 1) -> list[torch.Tensor]:
        """images [B, N, 3, H, W] -> the backbone's levels [B N, C_l, h_l, w_l]. With ``model.temporal_fusion:
        concat`` each keyframe's cameras are a batch of their own and the earlier keyframes' run without gradient,
        as BEVDet4D runs its previous frames (:meth:`by_keyframe`)."""
        B, N, _, H, W = images.shape
        return self.by_keyframe(self.backbone, images.reshape(B * N, 3, H, W), batch=B, n_frames=n_frames)

    def neck_features(self, images: torch.Tensor, n_frames: int = 1) -> torch.Tensor:
        """images [B, N, 3, H, W] in [0, 1] -> neck maps [B N, neck_channels, h, w]."""
        return self.by_keyframe(self.neck, self.backbone_levels(images, n_frames), batch=images.shape[0],
                                n_frames=n_frames)

    def depth_and_context(self, images: torch.Tensor, K: Optional[torch.Tensor] = None,
                          T_ego_cam: Optional[torch.Tensor] = None, n_frames: int = 1,
                          camera: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """images [B, N, 3, H, W] -> depth distribution [B, N, D, h, w] and context maps [B, N, C, h, w]; with
        ``model.temporal_stereo``, ``n_frames`` >= 2 and the cameras (K, T_ego_cam) the stereo-refined depth.
        ``camera``: the camera parameters [B, N, 27] the camera-aware depth net reads (there required)."""
        depth_prob, context, _ = self._lift_inputs(images, K, T_ego_cam, n_frames, camera)
        return depth_prob, context

    def _depth_net_outputs(self, neck: torch.Tensor, camera: Optional[torch.Tensor], batch: int, n_frames: int
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits [B N, D, h, w], context [B N, C, h, w]) of the monocular depth net over neck maps [B N, c, h, w]
        (:meth:`by_keyframe`)."""
        if self.camera_aware:
            return self.by_keyframe(self.depth_net, neck, self._camera_rows(camera), batch=batch, n_frames=n_frames)
        out = self.by_keyframe(self.depth_net, neck, batch=batch, n_frames=n_frames)  # (B N, D + C, h, w)
        return out[:, : self.n_depth], out[:, self.n_depth:]

    def _camera_rows(self, camera: Optional[torch.Tensor]) -> torch.Tensor:
        if camera is None:
            raise ValueError("model.depth_net camera_aware needs the camera parameters [B, N, 27]")
        return camera.reshape(-1, camera.shape[-1])

    def _lift_inputs(self, images, K, T_ego_cam, n_frames, camera=None):
        if self.authors_stereo:
            return self._lift_inputs_authors_stereo(images, K, T_ego_cam, n_frames, camera)
        B, N, _, H, W = images.shape
        neck = self.neck_features(images, n_frames)
        logits, context = self._depth_net_outputs(neck, camera, B, n_frames)
        h, w = logits.shape[-2:]
        logits = logits.reshape(B, N, self.n_depth, h, w)
        context = context.reshape(B, N, self.lift_channels, h, w)
        points = None if K is None else frustum_points(K, T_ego_cam, (H, W), (h, w), self.depths, self.cells)
        if self.stereo is not None and n_frames >= 2 and points is not None:
            logits = self.stereo(logits, neck, points, K, T_ego_cam, (H, W), n_frames)
        return logits.softmax(dim=2), context, points

    def _lift_inputs_authors_stereo(self, images, K, T_ego_cam, n_frames, camera=None):
        """:meth:`_lift_inputs` with ``model.stereo_cost: authors``: the depth logits of
        :class:`~langocc.model.stereo_authors.BEVStereoDepth` from the depth net's hidden features and the
        backbone's stride-4 maps."""
        B, N, _, H, W = images.shape
        levels = self.backbone_levels(images, n_frames)
        neck = self.by_keyframe(self.neck, levels, batch=B, n_frames=n_frames)
        if self.camera_aware:  # the depth-gated map x_d and the gated context
            hidden, context = self.by_keyframe(self.depth_net.gated, neck, self._camera_rows(camera), batch=B,
                                               n_frames=n_frames)
        else:
            hidden = self.by_keyframe(self.depth_net[:3], neck, batch=B, n_frames=n_frames)  # 3x3 conv-BN-ReLU
            context = self.depth_net[3](hidden)
        h, w = hidden.shape[-2:]
        context = context.reshape(B, N, self.lift_channels, h, w)
        stereo = levels[self.backbone.strides.index(STEREO_STRIDE)]
        points = stereo_points = None
        if K is not None:
            points = frustum_points(K, T_ego_cam, (H, W), (h, w), self.depths, self.cells)
            if n_frames >= 2:
                M = N // n_frames
                stereo_points = frustum_points(K[:, : N - M], T_ego_cam[:, : N - M], (H, W),
                                               tuple(stereo.shape[-2:]), self.depths, self.cells)
        q = self.stereo.probabilities(stereo, stereo_points, K, T_ego_cam, (H, W), n_frames, B)
        logits = self.by_keyframe(self.stereo.logits, hidden, q, batch=B, n_frames=n_frames)
        return logits.view(B, N, self.n_depth, h, w).softmax(dim=2), context, points

    def forward(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, n_frames: int = 1,
                return_depth: bool = False, camera: Optional[torch.Tensor] = None):
        """The lifted volume [B, C, X, Y, Z] of images [B, N, 3, H, W] (K [B, N, 3, 3] at (H, W), T_ego_cam
        [B, N, 4, 4]); with ``return_depth`` also the depth distribution [B, N, D, h, w] it was lifted with.

        With ``n_frames`` F > 1 the N cameras are F keyframes' (``data.num_input_frames``, posed in ego(t0)): the
        sum-pooled volume is divided by F, the mean of the F keyframes' volumes, to keep one keyframe's scale
        (``model.temporal_fusion: concat``: :meth:`_concatenated_volume`). With ``model.stereo_reference_frame``
        the oldest of F >= 2 keyframes is not lifted: it only gave the next one its stereo cost (BEVStereo4D's
        extra reference frame), and the volume is that of the F - 1 newer ones.
        With ``model.temporal_stereo`` each keyframe's depth but the oldest's is refined by temporal stereo against
        the next older one (:class:`~langocc.model.stereo.TemporalStereo`); with F = 1 the depth is monocular.
        ``camera`` [B, N, 27]: the camera parameters of ``model.depth_net: camera_aware``
        (:func:`langocc.model.depth_net.camera_parameters_of_inputs`)."""
        depth_prob, context, points = self._lift_inputs(images, K, T_ego_cam, n_frames, camera)
        if self.reference_frame and n_frames >= 2:  # the oldest keyframe was the stereo reference only
            kept = depth_prob.shape[1] // n_frames * (n_frames - 1)
            depth_prob, context, points, n_frames = (depth_prob[:, :kept], context[:, :kept], points[:, :kept],
                                                     n_frames - 1)
        if self.concat:
            vol = self._concatenated_volume(depth_prob, context, points, n_frames)
        else:
            vol = pool_frustum_to_voxels(depth_prob, context, points, self.grid)
            vol = vol if n_frames == 1 else vol / n_frames
        return (vol, depth_prob) if return_depth else vol

    def _concatenated_volume(self, depth_prob, context, points, n_frames: int) -> torch.Tensor:
        """``model.temporal_fusion: concat``: ``[V_t | sg(mean_{f >= 1} V_{t-f})]`` [B, 2C, X, Y, Z], each keyframe's
        cameras pooled on their own; with one input keyframe the second half is ``sg(V_t)`` (a scene's first
        keyframe is its own previous one, as the input clamps it)."""
        M = depth_prob.shape[1] // n_frames
        now = pool_frustum_to_voxels(depth_prob[:, :M], context[:, :M], points[:, :M], self.grid)
        if n_frames == 1:
            return torch.cat([now, now.detach()], dim=1)
        before = pool_frustum_to_voxels(depth_prob[:, M:].detach(), context[:, M:].detach(), points[:, M:],
                                        self.grid) / (n_frames - 1)
        return torch.cat([now, before], dim=1)
