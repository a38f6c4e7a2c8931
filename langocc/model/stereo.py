"""Temporal stereo (BEVStereo-style): a cost volume over the LSS depth bins against the previous keyframe.

Take a current camera (K, T = T_ego_cam) and the same camera one input keyframe earlier (K', T', posed in the same
ego(t0), :mod:`langocc.pipeline.formats.model_input`). The frustum point of feature cell (i, j) at depth bin k
(:func:`langocc.model.lifting.frustum_points`, the points the lifting pools)

    x_k = T (d_k K^-1 [u_j, v_i, 1]^T)                                   (ego(t0))

is seen by the previous camera at

    [a, b, z]^T = K' [I | 0] T'^-1 [x_k; 1],   (u', v') = (a / z, b / z)

and is *valid* when z > ``MIN_DEPTH`` and (u', v') lies inside the image, -0.5 <= u' <= W - 0.5 and
-0.5 <= v' <= H - 0.5 (pixel p covers [p - 0.5, p + 0.5]); in ``F.grid_sample``'s normalised coordinates
(``align_corners=False``) that is |g| <= 1 with ``g = (2 (u' + 0.5) / W - 1, 2 (v' + 0.5) / H - 1)``, the same for
any feature stride. With ``model.frustum_cells: corners`` (BEVDet's cells, corner to corner) the coordinates are
BEVStereo's ``g = (2 u' / (W - 1) - 1, 2 v' / (H - 1) - 1)``, sampled with ``align_corners=True``, and valid
means 0 <= u' <= W - 1, 0 <= v' <= H - 1. The previous keyframe's stereo features F' [C, h, w] are sampled there
bilinearly, ``s_k = F'(g_k)`` (border values between the outer cell centres and the image edge; 0 where not
valid), and the cost volume is the group-wise correlation (GwcNet) of the current cell's stereo feature f with
them, C channels in G groups of C / G:

    c_{g,k}(i, j) = (G / C) sum_{c in group g} f_c(i, j) s_{k,c}(i, j)          ([B, N, G, D, h, w]; 0 where invalid)

At the true depth d_k* of the surface seen by the cell, ``s_k*`` is the feature of the same surface point seen from
the previous pose, so for view-consistent features the correlation peaks there (``tests/model/test_stereo.py``).

**Fusion into the depth distribution** (:class:`TemporalStereo`). With m_k(i, j) the validity mask,

    logits_k = mono_k + R([c_1..G,k | m_k])_k,        p = softmax_k(logits)

R is a small 3D CNN over (depth, h, w) (``Conv3d(G + 1 -> 8, 3) - ReLU - Conv3d(8 -> 1, 3)``, replicate padding):
one stereo logit per bin, added to the monocular logits of the LSS head. Replicate padding makes R of an input that
is constant along the depth constant along the depth, so a cost volume without depth information changes nothing
after the softmax: with zero motion between the keyframes (the scene's first keyframe is its own previous one,
:func:`~langocc.pipeline.formats.model_input.input_keyframes`; or a standing ego) every bin samples the cell itself,
the cost is flat along the depth and the depth is exactly the monocular one; so is the depth of a keyframe with no
previous one in the input (a zero cost volume; R is not run for it). The lifting then pools every input keyframe's
cameras with their depth (stereo-refined, or monocular for the oldest) and averages the keyframes' volumes
(:class:`langocc.model.lifting.LSSEncoder`).

Differences from BEVStereo / BEVDet's ``LSSViewTransformerBEVStereo``: the stereo features here are a 1x1
projection of the neck features at the lifting stride (theirs: the backbone's stride-4 features, the cost volume at
stride 4 then strided down); the cost is the group-wise correlation, differentiable (theirs: the sum of absolute
differences over groups of 4 channels, softmax over the bins, computed without gradient, invalid samples + 5);
the refined logits are ``mono + R(cost)`` (theirs: the cost volume concatenated to the depth net's features before
its last blocks); no iterative depth-range sampling (the original BEVStereo's mu / sigma).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["MIN_DEPTH", "STEREO_CHANNELS", "STEREO_GROUPS", "project_to_camera", "sample_features",
           "group_correlation", "cost_volume", "TemporalStereo"]

MIN_DEPTH = 1e-3
"""Points with a camera z-depth at or below this (m) are not seen by that camera (masked)."""
STEREO_CHANNELS = 32
"""C: channels of the stereo features (a 1x1 projection of the neck features)."""
STEREO_GROUPS = 8
"""G: groups of the correlation (C / G = 4 channels each, BEVStereo's group size)."""


@torch.no_grad()
def project_to_camera(points: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, image_hw: tuple[int, int],
                      cells: str = "centres", mask_outside: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego points [B, N, D, h, w, 3] into cameras (K [B, N, 3, 3], T_ego_cam [B, N, 4, 4], one per
    (b, n)): ``grid_sample`` coordinates [B, N, D, h, w, 2] (-2 where not valid) and the validity mask
    [B, N, D, h, w] (in front of the camera and |g| <= 1, see the module docstring). ``cells`` centres:
    ``g = 2 (u' + 1/2) / W - 1`` for ``align_corners=False``; corners (BEVStereo's): ``g = 2 u' / (W - 1) - 1`` for
    ``align_corners=True``, the convention of ``model.frustum_cells``. ``mask_outside`` False: only the points
    behind the camera get -2 (BEVStereo's grid: the others keep their coordinates, inside the image or not)."""
    H, W = image_hw
    with torch.autocast(device_type=points.device.type, enabled=False):  # bf16 misplaces u' by up to 7 px at 704
        T_cam_ego = torch.linalg.inv(T_ego_cam.double()).float()
        P = K.float() @ T_cam_ego[..., :3, :]  # (B, N, 3, 4): ego -> [a, b, z]
        proj = torch.einsum("bnij,bndhwj->bndhwi", P[..., :3], points.float()) + P[..., None, None, None, :, 3]
    z = proj[..., 2]
    zc = z.clamp_min(MIN_DEPTH)
    if cells == "corners":
        gx = 2.0 * (proj[..., 0] / zc) / max(W - 1, 1) - 1.0
        gy = 2.0 * (proj[..., 1] / zc) / max(H - 1, 1) - 1.0
    else:
        gx = 2.0 * (proj[..., 0] / zc + 0.5) / W - 1.0
        gy = 2.0 * (proj[..., 1] / zc + 0.5) / H - 1.0
    valid = (z > MIN_DEPTH) & (gx.abs() <= 1.0) & (gy.abs() <= 1.0)
    grid = torch.stack([gx, gy], dim=-1)
    keep = valid if mask_outside else z > MIN_DEPTH
    return torch.where(keep[..., None], grid, torch.full_like(grid, -2.0)), valid


def sample_features(features: torch.Tensor, grid: torch.Tensor, valid: Optional[torch.Tensor],
                    cells: str = "centres") -> torch.Tensor:
    """Bilinear samples [B, N, C, D, h, w] of feature maps [B, N, C, h', w'] at ``grid`` [B, N, D, h, w, 2]
    (:func:`project_to_camera` with the same ``cells``: ``align_corners`` True for corners), 0 where not
    ``valid``; ``valid`` None: BEVStereo's sampling, zero padding outside the map and no mask. Differentiable in
    ``features``. Sampled in the grid's dtype (float32: a bf16 grid is off by up to 0.7 px at 704 px)."""
    B, N, C = features.shape[:3]
    D, h, w = grid.shape[2:5]
    g = grid.reshape(B * N, D * h, w, 2)
    s = F.grid_sample(features.reshape(B * N, C, *features.shape[-2:]).to(g.dtype), g, mode="bilinear",
                      padding_mode="border" if valid is not None else "zeros",
                      align_corners=cells == "corners")  # (B N, C, D h, w)
    s = s.view(B, N, C, D, h, w)
    return s if valid is None else s * valid[:, :, None].to(s.dtype)


def group_correlation(current: torch.Tensor, sampled: torch.Tensor, groups: int) -> torch.Tensor:
    """``c_{g,k} = (G / C) sum_{c in group g} f_c s_{k,c}``: current features [B, N, C, h, w] and samples
    [B, N, C, D, h, w] -> [B, N, G, D, h, w]."""
    B, N, C, h, w = current.shape
    if C % groups:
        raise ValueError(f"{C} stereo channels do not split into {groups} groups")
    D = sampled.shape[3]
    f = current.reshape(B, N, groups, C // groups, 1, h, w)
    return (f * sampled.reshape(B, N, groups, C // groups, D, h, w)).mean(dim=3)


def cost_volume(current: torch.Tensor, previous: torch.Tensor, points: torch.Tensor, K_prev: torch.Tensor,
                T_prev: torch.Tensor, image_hw: tuple[int, int], groups: int = STEREO_GROUPS, cells: str = "centres"
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The cost volume [B, N, G, D, h, w] and its validity mask [B, N, D, h, w] of the current cameras' stereo
    features ``current`` [B, N, C, h, w] against ``previous`` [B, N, C, h, w], the same cameras one keyframe
    earlier (K_prev [B, N, 3, 3] at ``image_hw``, T_prev [B, N, 4, 4] camera -> ego(t0)), at the current cameras'
    frustum points [B, N, D, h, w, 3] (ego(t0)) placed by ``cells`` (``model.frustum_cells``). The formulas are in
    the module docstring."""
    grid, valid = project_to_camera(points, K_prev, T_prev, image_hw, cells)
    return group_correlation(current, sample_features(previous, grid, valid, cells), groups), valid


class TemporalStereo(nn.Module):
    """Stereo features (1x1 conv of the neck maps) and the cost-volume refinement R of the depth logits
    (module docstring: ``logits = mono + R([cost | mask])``)."""

    def __init__(self, in_channels: int, channels: int = STEREO_CHANNELS, groups: int = STEREO_GROUPS,
                 hidden: int = 8, cells: str = "centres"):
        super().__init__()
        self.groups, self.cells = groups, cells
        self.proj = nn.Conv2d(in_channels, channels, 1)
        self.refine = nn.Sequential(
            nn.Conv3d(groups + 1, hidden, 3, padding=1, padding_mode="replicate"), nn.ReLU(inplace=True),
            nn.Conv3d(hidden, 1, 3, padding=1, padding_mode="replicate"))

    def forward(self, logits: torch.Tensor, neck: torch.Tensor, points: torch.Tensor, K: torch.Tensor,
                T_ego_cam: torch.Tensor, image_hw: tuple[int, int], n_frames: int) -> torch.Tensor:
        """Refined depth logits [B, N, D, h, w] from the monocular ``logits`` [B, N, D, h, w], the neck maps
        [B N, c, h, w], the frustum points [B, N, D, h, w, 3] and the cameras (K at ``image_hw``, T_ego_cam) of
        ``n_frames`` keyframes (the N / F cameras of keyframe t first, then t-1's, ...). Camera n of keyframe f is
        matched with camera n of keyframe f + 1; the oldest keyframe's logits are returned unchanged."""
        if n_frames < 2:
            return logits
        B, N, D, h, w = logits.shape
        M = N // n_frames  # cameras per keyframe
        feats = self.proj(neck).view(B, N, -1, h, w)
        cost, valid = cost_volume(feats[:, : N - M], feats[:, M:], points[:, : N - M], K[:, M:], T_ego_cam[:, M:],
                                  image_hw, self.groups, self.cells)
        x = torch.cat([cost, valid[:, :, None].to(cost.dtype)], dim=2).flatten(0, 1)  # (B (N - M), G + 1, D, h, w)
        delta = self.refine(x).view(B, N - M, D, h, w)
        return torch.cat([logits[:, : N - M] + delta.to(logits.dtype), logits[:, N - M:]], dim=1)
