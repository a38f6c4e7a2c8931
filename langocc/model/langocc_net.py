"""LangOccNet: images -> voxel density V_sigma [B, X, Y, Z] in [0, 1] and features V_psi [B, L, X, Y, Z].

    V_f = LSS(I, K, T_ego_cam)               (depth distribution x context, pooled into the 3D grid)
    V_f <- BN(V_f)                           (with model.lift_norm: per-channel batch norm)
    V_f <- [V_f | x, y, z]                   (with model.position_channels: normalised voxel-centre coordinates)
    H   = Decoder3D(V_f)                     (3D CNN)
    V_sigma = sigmoid(Phi_sigma(H)),  V_psi = Phi_psi(H)     (per-voxel MLP heads)
    V_psi <- V_psi / |V_psi|                 (with model.normalize_voxel_features, per voxel, as the authors)

V_psi is returned factored (:class:`VoxelOutputs`): the head's last hidden activations plus a constant channel and
its affine output layer; ``outputs.features`` forms the dense volume on demand, the training renderer never does.

With ``model.rgb_head`` the language head is replaced by a spherical-harmonics colour head (the paper's RGB
geometry baseline); ``features`` then holds 3 (sh_degree + 1)^2 SH coefficients per voxel.

Input images of another size than ``model.image_size`` are resized (bilinear) and K is rescaled accordingly
(pixel-centre convention of :func:`langocc.geometry.scale_intrinsics`).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from langocc.config import ExperimentConfig, GridConfig, ModelConfig
from langocc.model.decoder3d import Decoder3D
from langocc.model.depth_net import camera_parameters_of_inputs
from langocc.model.heads import DensityHead, LanguageHead, SHColorHead, sh_n_coeffs, sh_to_rgb
from langocc.model.lifting import LSSEncoder
from langocc.rendering.sampling import grid_padding, grid_sample_coords, inside_grid

__all__ = ["VoxelOutputs", "LangOccNet", "normalize_factored", "query_density", "query_volume", "readout_grid",
           "resize_inputs", "voxel_positions"]


class VoxelOutputs:
    """Network outputs on the voxel grid: ``density`` [B, X, Y, Z] in [0, 1] and ``features`` [B, L, X, Y, Z] (a
    channels-last view: ``features.permute(0, 2, 3, 4, 1)`` is contiguous).

    ``VoxelOutputs(density, features)`` holds a dense feature volume. :class:`LangOccNet` returns the feature volume
    *factored* instead: ``basis`` [B, K + 1, X, Y, Z] (channels-last view) = the feature head's last hidden
    activations ``z`` (K channels) and a constant 1, ``projection`` = the head's output layer (``W`` [L, K], ``b``
    [L]), so ``psi = W z + b = [W | b] basis``. With ``model.normalize_voxel_features`` every voxel's basis is
    divided by ``|psi|`` (constant channel included), so ``[W | b] basis = psi / |psi|``
    (:func:`normalize_factored`). ``features`` is then computed densely on first access (and kept).
    Since ``psi`` is affine in the basis and the rendering weights sum over voxels, rendering commutes with it:
    ``sum_i w_i psi(p_i) = [W | b] sum_i w_i basis(p_i)``; :func:`langocc.rendering.render_outputs` renders the K + 1
    basis channels and applies :meth:`project` per ray, so the dense [L, X, Y, Z] volume and its gradient never
    exist in training. Assigning ``features`` replaces the factored form.
    """

    def __init__(self, density: torch.Tensor, features: Optional[torch.Tensor] = None, *,
                 basis: Optional[torch.Tensor] = None, projection: Optional[nn.Linear] = None):
        if features is None and (basis is None or projection is None):
            raise ValueError("VoxelOutputs needs features, or basis and projection")
        self.density = density
        self.depth_prob: Optional[torch.Tensor] = None
        """[B, N, D, h, w] the encoder's depth distribution of every input camera (set by LangOccNet.forward)."""
        self._features = features
        self.basis = None if features is not None else basis
        self.projection = None if features is not None else projection
        self._grad_enabled = torch.is_grad_enabled()  # the lazy dense features follow the mode of the forward

    @property
    def features(self) -> torch.Tensor:
        if self._features is None:
            with torch.set_grad_enabled(self._grad_enabled):
                W, b = self.projection.weight, self.projection.bias
                f = self.basis.permute(0, 2, 3, 4, 1).to(W.dtype)  # (B, X, Y, Z, K + 1)
                psi = F.linear(f[..., :-1], W)
                if b is not None:
                    psi = psi + f[..., -1:] * b
                self._features = psi.permute(0, 4, 1, 2, 3)
        return self._features

    @features.setter
    def features(self, value: torch.Tensor) -> None:
        self._features, self.basis, self.projection = value, None, None

    @property
    def formed(self) -> bool:
        """True once the dense feature volume exists (given, assigned, or read)."""
        return self._features is not None

    @property
    def factored(self) -> bool:
        """True while the features are held as basis + projection (not yet replaced by a dense volume)."""
        return self.basis is not None

    def project(self, rendered_basis: torch.Tensor) -> torch.Tensor:
        """Rendered basis [R, K + 1] -> rendered features [R, L]: ``W f[:K] + f[K] b`` (``f[K]`` = the summed
        rendering weights that met the volume)."""
        W, b = self.projection.weight, self.projection.bias
        out = F.linear(rendered_basis[:, :-1], W.to(rendered_basis.dtype))
        if b is not None:
            out = out + rendered_basis[:, -1:] * b.to(rendered_basis.dtype)
        return out

    def is_finite(self) -> bool:
        """No NaN / inf in the density and the feature volume (the basis and the projection when factored)."""
        with torch.no_grad():
            if not bool(torch.isfinite(self.density).all()):
                return False
            if not self.factored:
                return bool(torch.isfinite(self._features).all())
            return all(bool(torch.isfinite(t).all()) for t in (self.basis, *self.projection.parameters()))


def normalize_factored(basis: torch.Tensor, projection: nn.Module, eps: float = 1e-12) -> torch.Tensor:
    """Per-voxel L2 normalisation of factored features: channels-last ``basis`` [..., K + 1] -> ``basis / max(|psi|,
    eps)`` with ``psi = P basis``, ``P = [W | b]`` [L, K + 1]; ``|psi|^2 = basis^T (P^T P) basis`` (a (K + 1)^2 Gram
    matrix, so the L-channel volume is never formed). Equals ``F.normalize(psi, dim=-1)`` after projection."""
    W, b = projection.weight, projection.bias
    P = torch.cat([W, (b if b is not None else W.new_zeros(W.shape[0]))[:, None]], dim=1).to(basis.dtype)
    n2 = ((basis @ (P.T @ P)) * basis).sum(dim=-1, keepdim=True)
    return basis / torch.sqrt(torch.clamp(n2, min=0.0)).clamp_min(eps)


def resize_inputs(images: torch.Tensor, K: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize images [B, N, 3, H, W] to ``size`` (H', W') and rescale K [B, N, 3, 3]: ``K' = S K`` with
    ``S: u -> s (u + 0.5) - 0.5`` per axis (so ``f' = s f``, ``c' = s (c + 0.5) - 0.5`` for a pinhole K; an
    augmented K, :mod:`langocc.augmentation`, is rescaled the same way)."""
    B, N, _, H, W = images.shape
    if (H, W) == tuple(size):
        return images, K
    Hn, Wn = size
    out = F.interpolate(images.reshape(B * N, 3, H, W), size=(Hn, Wn), mode="bilinear", align_corners=False,
                        antialias=True)
    sx, sy = Wn / W, Hn / H
    S = K.new_tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return out.view(B, N, 3, Hn, Wn), S @ K


def voxel_positions(shape) -> torch.Tensor:
    """[1, 3, X, Y, Z] normalised voxel-centre coordinates: ``(2 idx + 1) / n - 1`` per axis, in (-1, 1)."""
    axes = [(2 * torch.arange(n, dtype=torch.float32) + 1) / n - 1 for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"))[None]


def readout_grid(grid: GridConfig) -> GridConfig:
    """The grid convention of the point readout (:func:`query_volume`): always voxel centres at ``min + (idx + 0.5)
    voxel_size`` (Occ3D's; the authors' evaluation reads points with ``grid_sample(align_corners=False)``, the same
    positions), whatever ``grid.lookup`` the renderer uses."""
    return dataclasses.replace(grid, lookup="centres")


def query_volume(outputs: VoxelOutputs, points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Trilinear density [B, P] and features [B, P, L] at points [B, P, 3] (grid frame).

    Voxel centres at ``min + (idx + 0.5) voxel_size`` (:func:`readout_grid`); density 0 outside the bounds. Between
    the outer centres and the bounds: the border voxel's value with ``grid.lookup: centres``; with ``bounds`` (the
    authors' code) zero padding, as their evaluation script reads points.
    """
    dens = query_density(outputs.density, points, grid)
    g = grid_sample_coords(points.to(outputs.density.dtype), readout_grid(grid))[:, :, None, None, :]
    feats = F.grid_sample(outputs.features, g, mode="bilinear", padding_mode=grid_padding(grid), align_corners=True)
    return dens, feats[:, :, :, 0, 0].transpose(1, 2)


def query_density(density: torch.Tensor, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Trilinear density [B, P] of the volume ``density`` [B, X, Y, Z] at points [B, P, 3] (grid frame), 0 outside
    the bounds: the density part of :func:`query_volume`, without touching the feature volume."""
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != density.shape[0]:
        raise ValueError(f"points must be [B={density.shape[0]}, P, 3], got {tuple(points.shape)}")
    pts = points.to(density.dtype)
    g = grid_sample_coords(pts, readout_grid(grid))[:, :, None, None, :]  # (B, P, 1, 1, 3)
    dens = F.grid_sample(density[:, None], g, mode="bilinear", padding_mode=grid_padding(grid), align_corners=True)
    return dens[:, 0, :, 0, 0] * inside_grid(pts, grid).to(pts.dtype)


class LangOccNet(nn.Module):
    """``LangOccNet(cfg)`` with an :class:`ExperimentConfig`, or ``LangOccNet(model_cfg, grid_cfg)``."""

    def __init__(self, cfg: Union[ExperimentConfig, ModelConfig], grid: Optional[GridConfig] = None):
        super().__init__()
        if isinstance(cfg, ExperimentConfig):
            model_cfg, grid = cfg.model, cfg.grid
        else:
            model_cfg = cfg
            if grid is None:
                raise ValueError("LangOccNet(ModelConfig, GridConfig): the grid is required")
        self.cfg, self.grid = model_cfg, grid
        self.encoder = LSSEncoder(model_cfg, grid)
        n_pos = 3 if model_cfg.position_channels else 0
        self.lift_norm = nn.BatchNorm3d(self.encoder.out_channels) if model_cfg.lift_norm else None
        self.decoder = Decoder3D(self.encoder.out_channels + n_pos, tuple(model_cfg.decoder_channels),
                                 model_cfg.decoder_out)
        self.register_buffer("positions", voxel_positions(grid.shape) if n_pos else None, persistent=False)
        c = model_cfg.decoder_out
        act = model_cfg.head_activation
        self.density_head = DensityHead(c, model_cfg.head_hidden, model_cfg.head_layers, act)
        if model_cfg.rgb_head:
            self.feature_head = SHColorHead(c, model_cfg.head_hidden, model_cfg.head_layers, model_cfg.sh_degree, act)
            self.feature_dim = 3 * sh_n_coeffs(model_cfg.sh_degree)
        else:
            self.feature_head = LanguageHead(c, model_cfg.head_hidden, model_cfg.head_layers, model_cfg.feature_dim,
                                             bounded=model_cfg.unit_features, activation=act)
            self.feature_dim = model_cfg.feature_dim
        self._last: Optional[VoxelOutputs] = None

    def forward(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, *,
                n_frames: int = 1, ida: Optional[torch.Tensor] = None, bda: Optional[torch.Tensor] = None
                ) -> VoxelOutputs:
        """images [B, N, 3, H, W] float in [0, 1]; K [B, N, 3, 3] at (H, W); T_ego_cam [B, N, 4, 4] camera ->
        ego(t0). Returns :class:`VoxelOutputs` (features factored).

        ``n_frames`` F (``data.num_input_frames``): the N cameras are those of F keyframes, the current keyframe's
        N / F first, then the previous keyframes' (t-1, t-2, ...), every pose in ego(t0): the encoder lifts all
        of them (the paper's temporal input).

        ``ida`` [B, N, 3, 3] (the image augmentation's affine of each camera, K = ida K_image) and ``bda`` [B, 3, 3]
        (the BEV flip) only reach the camera-aware depth net's camera parameters (``model.depth_net:
        camera_aware``); None is the identity (no augmentation)."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N, 3, H, W], got {tuple(images.shape)}")
        B, N = images.shape[:2]
        if K.shape != (B, N, 3, 3) or T_ego_cam.shape != (B, N, 4, 4):
            raise ValueError(f"K must be [{B},{N},3,3] and T_ego_cam [{B},{N},4,4], got {tuple(K.shape)}, "
                             f"{tuple(T_ego_cam.shape)}")
        if n_frames < 1 or N % n_frames:
            raise ValueError(f"n_frames={n_frames} must divide the {N} cameras (keyframes x cameras per keyframe)")
        K_given = K.float()
        images, K = resize_inputs(images.float(), K_given, tuple(self.cfg.image_size))
        camera = {}
        if self.encoder.camera_aware:  # A: the given image -> the network input, after the augmentation's affine
            with torch.autocast(device_type=K.device.type, enabled=False):
                A = K @ torch.linalg.inv(K_given)
                A = A if ida is None else A @ ida.to(A)
            camera = {"camera": camera_parameters_of_inputs(K, T_ego_cam.float(), n_frames, A, bda)}
        vox, depth_prob = self.encoder(images, K, T_ego_cam.float(), n_frames=n_frames, return_depth=True, **camera)
        if self.lift_norm is not None:
            vox = self.lift_norm(vox)
        if self.positions is not None:
            vox = torch.cat([vox, self.positions.to(vox.dtype).expand(vox.shape[0], -1, -1, -1, -1)], dim=1)
        hidden = self.decoder(vox).permute(0, 2, 3, 4, 1)  # (B, X, Y, Z, C) channels-last
        density = self.density_head(hidden)  # (B, X, Y, Z)
        z = self.feature_head.hidden(hidden)  # (B, X, Y, Z, K): the feature head up to its output layer
        basis = torch.cat([z, z.new_ones(z.shape[:-1] + (1,))], dim=-1)  # (B, X, Y, Z, K + 1)
        if self.cfg.normalize_voxel_features and not self.cfg.rgb_head:
            basis = normalize_factored(basis, self.feature_head.projection)
        basis = basis.permute(0, 4, 1, 2, 3)  # (B, K + 1, X, Y, Z), a channels-last view
        out = VoxelOutputs(density, basis=basis, projection=self.feature_head.projection)  # features: lazy, dense
        out.depth_prob = depth_prob
        # kept for query() only at inference: in training it would hold the volumes (and their graph) of the
        # previous step alive during the next forward
        self._last = None if torch.is_grad_enabled() else out
        return out

    def query(self, points: torch.Tensor, outputs: Optional[VoxelOutputs] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear (density [B, P], features [B, P, L]) at points [B, P, 3] in ego(t0), from ``outputs`` or the
        outputs of the last :meth:`forward` run without gradients (see :func:`query_volume`)."""
        outputs = outputs if outputs is not None else self._last
        if outputs is None:
            raise ValueError("query() needs outputs: pass outputs=, or call forward() under torch.no_grad() first")
        return query_volume(outputs, points, self.grid)

    def features_to_rgb(self, rendered_sh: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """RGB head only: colours [R, 3] of rendered SH coefficients [R, 3K] along ray directions [R, 3]."""
        if not self.cfg.rgb_head:
            raise ValueError("features_to_rgb needs model.rgb_head: true")
        return sh_to_rgb(rendered_sh, directions, self.cfg.sh_degree)
