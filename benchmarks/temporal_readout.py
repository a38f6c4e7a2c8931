"""What the previous keyframes bring to a lifted model's points readout (``data.num_input_frames``, session 27).

``python benchmarks/retrieval_ceiling.py ... --checkpoint RUN/checkpoint.pt --input-frames F`` adds the rows of
:func:`temporal_rows` beside the checkpoint's own (which read it as ``langocc evaluate`` does):

* ``F keyframes in``: the model fed the cameras of keyframes t .. t-F+1 (``langocc evaluate --input-frames F``);
* ``F keyframes in the lifted term only``: the 3D path (volume, density, the 3D head's ``h``) of keyframe t alone,
  and the lifted term ``c(x)`` averaged over all 6F views: whether a loss comes from the 3D path's input or from
  the previous keyframes' pixels;
* ``F keyframes, views weighted by transmittance``: as the first, with each view n of ``c(x)`` weighted by the
  transmittance of the model's own density between camera n's centre ``o_n`` and x (:func:`view_transmittance`):
  ``c(x) = sum_n valid_n T_n(x) f_n(x) / sum_n valid_n T_n(x)``. A previous keyframe's camera whose line of sight
  to x is blocked (an object between the two ego positions) then weighs little. Moving objects are not handled:
  the density is keyframe t's.
* ``F keyframes, views weighted by transmittance and agreement``: as the last, with each previous keyframe's view
  also weighted by how well its 2D-head prediction at x agrees with that of keyframe t's own views,
  ``a_n(x) = max(0, cos(W f_n(x) + b, W f_t(x) + b))^4`` (f_t the transmittance-weighted mean of keyframe t's views;
  where no view of keyframe t sees x, the previous views keep their transmittance weights). A point on an object
  that has moved since t-1 reads t-1's pixels where the object is not, whose prediction disagrees with keyframe
  t's: camera-only, at test time, a stand-in for the motion compensation the paper leaves to future work.

The last three are diagnostics, not options of the model.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from langocc.config import GridConfig
from langocc.model.langocc_net import LiftedPointReadout, query_density
from langocc.model.voxel_sampling import project_to_cameras
from langocc.pipeline.evaluate import predict_keyframe, query_points, set_lifted_readout

__all__ = ["view_transmittance", "VisibilityWeightedReadout", "temporal_rows", "temporal_row_names"]


def view_transmittance(density: torch.Tensor, origins: torch.Tensor, points: torch.Tensor, grid: GridConfig, *,
                       margin: float = 1.0, n_samples: int = 24, density_scale: float = 1.0) -> torch.Tensor:
    """Transmittance [N, P] from each origin to each point through the density volume, stopping ``margin`` before
    the point (its own surface is not counted):

        T_n(x) = exp(-sum_j sigma(o_n + s_j (x - o_n)) delta),   s_j = a (j + 1/2) / S,
        a = max(0, 1 - margin / |x - o_n|),   delta = a |x - o_n| / S,
        sigma = density_scale * trilinear(density)   (0 outside the grid)

    density [X, Y, Z] (one sample's); origins [N, 3]; points [P, 3], all in the grid's frame.
    """
    d = points[None] - origins[:, None]  # (N, P, 3)
    length = d.norm(dim=-1).clamp_min(1e-6)
    reach = (1.0 - margin / length).clamp_min(0.0)  # the share of the segment integrated
    s = (torch.arange(n_samples, dtype=points.dtype, device=points.device) + 0.5) / n_samples
    samples = origins[:, None, None] + (reach[..., None] * s)[..., None] * d[:, :, None]  # (N, P, S, 3)
    sigma = density_scale * query_density(density[None], samples.reshape(1, -1, 3), grid).view(*samples.shape[:3])
    return torch.exp(-(sigma.sum(-1) * reach * length / n_samples))


class VisibilityWeightedReadout(LiftedPointReadout):
    """:class:`~langocc.model.langocc_net.LiftedPointReadout` whose views are weighted by
    :func:`view_transmittance` through ``density`` [B, X, Y, Z] (the module docstring)."""

    def __init__(self, base: LiftedPointReadout, density: torch.Tensor, margin: float = 1.0, n_samples: int = 24,
                 agreement_power: float = 0.0, n_current: int = 0):
        super().__init__(base.head_features, base.context, base.K, base.T_ego_cam, base.image_hw, base.image_head,
                         base.normalize, base.grid)
        self.density, self.margin, self.n_samples = density, margin, n_samples
        self.agreement_power, self.n_current = agreement_power, n_current
        """With ``agreement_power`` p > 0 the views after the first ``n_current`` (the previous keyframes') are also
        weighted by ``max(0, cos(pred_n, pred_t))^p`` (the module docstring)."""

    def parts(self, b: int, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h_pts = self.residual(b, points)
        uv, valid = project_to_cameras(points.to(self.K.dtype), self.K[b:b + 1], self.T_ego_cam[b:b + 1],
                                       self.image_hw)
        w = valid[0].to(points.dtype) * view_transmittance(self.density[b].float(), self.T_ego_cam[b, :, :3, 3],
                                                           points, self.grid, margin=self.margin,
                                                           n_samples=self.n_samples)  # (N, P)
        H, W = self.image_hw
        g = torch.stack([(uv[0, ..., 0] + 0.5) / W * 2 - 1, (uv[0, ..., 1] + 0.5) / H * 2 - 1], dim=-1)  # (N, P, 2)
        ctx = self.context[b]
        f = F.grid_sample(ctx, g[:, None].to(ctx.dtype), mode="bilinear", padding_mode="border",
                          align_corners=False)[:, :, 0]  # (N, C, P)
        Wm = self.image_head.weight.view(self.image_head.out_channels, self.image_head.in_channels)
        if self.agreement_power > 0 and 0 < self.n_current < len(w):
            k = self.n_current
            pred = F.linear(f.permute(0, 2, 1).to(Wm.dtype), Wm, self.image_head.bias)  # (N, P, L)
            now_w = w[:k].sum(0)  # (P,)
            now = (pred[:k] * w[:k, :, None]).sum(0) / now_w.clamp_min(1e-6)[:, None]  # (P, L)
            agree = F.cosine_similarity(pred[k:], now[None], dim=-1).clamp_min(0.0) ** self.agreement_power
            w = torch.cat([w[:k], w[k:] * torch.where(now_w > 0, agree, torch.ones_like(agree))])
        c = (f * w[:, None]).sum(0) / w.sum(0).clamp_min(1e-6)[None]  # (C, P)
        return h_pts, F.linear(c.T.to(Wm.dtype), Wm, self.image_head.bias)


def temporal_row_names(n_frames: int) -> tuple[str, str, str, str]:
    return (f"checkpoint: features at the points, {n_frames} keyframes in",
            f"checkpoint: {n_frames} keyframes in the lifted term only",
            f"checkpoint: {n_frames} keyframes, views weighted by transmittance",
            f"checkpoint: {n_frames} keyframes, views weighted by transmittance and agreement")


@torch.no_grad()
def temporal_rows(model, cfg, ckf, previous, pts: np.ndarray, margin: float = 1.0) -> dict[str, torch.Tensor]:
    """The four rows of the module docstring at points ``pts`` (N, 3) of keyframe ``ckf``, fed ``previous`` (its
    keyframes t-1, ... as :func:`~langocc.pipeline.train.batch.input_keyframes` gives them). Needs a
    ``lifted_image_head`` model on ``voxel_sampling``."""
    if not (model.cfg.lifted_image_head and model.cfg.encoder == "voxel_sampling"):
        raise ValueError("--input-frames rows need a model.lifted_image_head checkpoint on voxel_sampling")
    names = temporal_row_names(1 + len(previous))
    own = model.cfg.lifted_readout
    set_lifted_readout(model, "points")
    try:
        full = predict_keyframe(model, cfg, ckf, previous=previous)
        now = predict_keyframe(model, cfg, ckf)
    finally:
        set_lifted_readout(model, own)
    base, every = now.point_readout, full.point_readout  # keyframe t's 3D head; all views' context maps and poses
    lifted_only = LiftedPointReadout(base.head_features, every.context, every.K, every.T_ego_cam, base.image_hw,
                                     model.image_head, base.normalize, base.grid)
    p = torch.from_numpy(np.asarray(pts, dtype=np.float32))
    n_now = len(ckf.cameras)
    return {names[0]: query_points(model, full, pts)[1],
            names[1]: lifted_only.sample(0, p),
            names[2]: VisibilityWeightedReadout(full.point_readout, full.density, margin).sample(0, p),
            names[3]: VisibilityWeightedReadout(full.point_readout, full.density, margin, agreement_power=4.0,
                                                n_current=n_now).sample(0, p)}
