"""2D-to-3D lifting by projecting voxel centres into the cameras and sampling the image features there.

The parameter-free lifting of Simple-BEV (Harley et al., ICRA 2023) in 3D, without a depth distribution: for every
voxel centre ``x`` (ego frame) and camera n,

    [u, v, 1]^T z = K_n T_cam_ego,n x,     f_n(x) = bilinear sample of the camera's feature map at (u, v),

valid where ``z > min_depth`` and (u, v) lies inside the image; the voxel feature is the mean over the valid
cameras, plus one channel holding the number of cameras that see the voxel:

    V_f[x] = [ sum_n valid_n(x) f_n(x) / max(1, sum_n valid_n(x)),  sum_n valid_n(x) ]

Every voxel in view gets a feature (an LSS volume at a coarse feature stride leaves most far voxels empty and
its values scale with the depth probabilities), and where along a ray the surface lies is left to the 3D decoder.
Selected with ``model.encoder: voxel_sampling``. Backbone and neck are the LSS encoder's; the head after the neck
(3x3 conv-BN-ReLU, 1x1 conv) predicts ``lift_channels`` context channels and no depth bins.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from langocc.config import GridConfig, ModelConfig
from langocc.geometry import voxel_centres
from langocc.model.lifting import CameraEncoderBase

__all__ = ["project_to_cameras", "sample_camera_features", "VoxelSamplingEncoder"]


def project_to_cameras(points: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, image_hw: tuple[int, int],
                       min_depth: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates of ego points in every camera.

    points [P, 3]; K [B, N, 3, 3]; T_ego_cam [B, N, 4, 4] (camera -> ego). Returns uv [B, N, P, 2] (pixels, pixel
    centres at integers) and valid [B, N, P] (``z > min_depth`` and ``-0.5 <= u < W - 0.5``, same for v).
    """
    H, W = image_hw
    T_cam_ego = torch.linalg.inv(T_ego_cam)
    p = points.to(K.dtype)
    cam = torch.einsum("bnij,pj->bnpi", T_cam_ego[..., :3, :3], p) + T_cam_ego[..., None, :3, 3]
    z = cam[..., 2]
    pix = torch.einsum("bnij,bnpj->bnpi", K, cam)
    uv = pix[..., :2] / z.clamp_min(1e-6)[..., None]
    valid = (z > min_depth) & (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & \
        (uv[..., 1] < H - 0.5)
    return uv, valid


def sample_camera_features(feat: torch.Tensor, uv: torch.Tensor, valid: torch.Tensor,
                           image_hw: tuple[int, int]) -> torch.Tensor:
    """Mean over cameras of the bilinearly sampled features, and the count of cameras: [B, C + 1, P].

    feat [B, N, C, h, w] (a map covering the whole H x W image); uv [B, N, P, 2] image pixels; valid [B, N, P].
    A pixel (u, v) maps to the normalised coordinate ``(u + 0.5) / W * 2 - 1`` (align_corners=False).
    """
    B, N, C, h, w = feat.shape
    H, W = image_hw
    g = torch.stack([(uv[..., 0] + 0.5) / W * 2 - 1, (uv[..., 1] + 0.5) / H * 2 - 1], dim=-1)  # (B, N, P, 2)
    s = F.grid_sample(feat.reshape(B * N, C, h, w), g.reshape(B * N, 1, -1, 2).to(feat.dtype), mode="bilinear",
                      padding_mode="border", align_corners=False)  # (B N, C, 1, P)
    s = s.view(B, N, C, -1) * valid[:, :, None, :].to(feat.dtype)
    count = valid.to(feat.dtype).sum(dim=1)  # (B, P)
    mean = s.sum(dim=1) / count.clamp_min(1.0)[:, None, :]
    return torch.cat([mean, count[:, None, :]], dim=1)


class VoxelSamplingEncoder(CameraEncoderBase):
    """ResNet + FPN neck + context head, sampled at the projected voxel centres (see the module docstring)."""

    def __init__(self, model: ModelConfig, grid: GridConfig):
        super().__init__(model, grid)
        self.context = self.make_head(model, model.lift_channels)
        self.out_channels = model.lift_channels + 1
        centres = voxel_centres(grid.bounds, grid.shape).reshape(-1, 3).astype("float32")  # the volume's flat order
        self.register_buffer("centres", torch.from_numpy(centres), persistent=False)

    def context_maps(self, images: torch.Tensor) -> torch.Tensor:
        """The per-camera context maps [B, N, C, h, w] that :meth:`encode` samples (no lifting)."""
        ctx = self.context(self.neck_features(images))  # (B N, C, h, w)
        return ctx.view(*images.shape[:2], *ctx.shape[1:])

    def encode(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, n_frames: int = 1
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """(volume [B, C + 1, X, Y, Z], per-camera context maps [B, N, C, h, w] that were sampled).

        With ``n_frames`` F > 1 the N cameras are F keyframes' (``data.num_input_frames``, all posed in ego(t0)):
        the mean runs over every valid (keyframe, camera) view, and the count channel is divided by F, so that it
        keeps the scale of one keyframe's cameras."""
        B, N, _, H, W = images.shape
        ctx = self.context_maps(images)
        with torch.no_grad():
            uv, valid = project_to_cameras(self.centres, K, T_ego_cam, (H, W))
        vol = sample_camera_features(ctx, uv, valid, (H, W))  # (B, C + 1, P)
        if n_frames != 1:
            vol = torch.cat([vol[:, :-1], vol[:, -1:] / n_frames], dim=1)
        X, Y, Z = self.grid.shape
        return vol.view(B, -1, X, Y, Z), ctx

    def forward(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, n_frames: int = 1
                ) -> torch.Tensor:
        return self.encode(images, K, T_ego_cam, n_frames)[0]
