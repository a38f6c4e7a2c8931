"""LangOccNet: images -> voxel density V_sigma [B, X, Y, Z] in [0, 1] and features V_psi [B, L, X, Y, Z].

    V_f = encoder(I, K, T_ego_cam)           (LSS lifting into the 3D grid; pluggable, ``model.encoder``)
    V_f <- [V_f | x, y, z]                   (with model.position_channels: normalised voxel-centre coordinates)
    H   = Decoder3D(V_f)                     (3D CNN)
    V_sigma = sigmoid(Phi_sigma(H)),  V_psi = Phi_psi(H)     (per-voxel MLP heads)

With ``model.image_head`` a 1x1 conv also maps every camera's lifted context map to the teacher's feature space
(``VoxelOutputs.image_features`` [B, N, L, h, w]), a 2D training aid (``loss.image_distill_weight``); inference
never reads it, unless ``model.lifted_image_head`` adds the same map of the lifted volume to the voxel features:

    V_psi = W z + W_img V_f[:C] + b_img      (L2-normalised per voxel with model.unit_features; dense, formed lazily)

V_psi is returned factored (:class:`VoxelOutputs`): the head's last hidden activations plus a constant channel and
its affine output layer; ``outputs.features`` forms the dense volume on demand, the training renderer never does.

With ``model.rgb_head`` the language head is replaced by a spherical-harmonics colour head (the paper's RGB
geometry baseline); ``features`` then holds 3 (sh_degree + 1)^2 SH coefficients per voxel.

Input images of another size than ``model.image_size`` are resized (bilinear) and K is rescaled accordingly
(pixel-centre convention of :func:`langocc.geometry.scale_intrinsics`).
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from langocc.config import ExperimentConfig, GridConfig, ModelConfig
from langocc.model.decoder3d import Decoder3D
from langocc.model.heads import DensityHead, LanguageHead, SHColorHead, sh_n_coeffs, sh_to_rgb
from langocc.model.lifting import build_encoder
from langocc.model.voxel_sampling import project_to_cameras, sample_camera_features
from langocc.rendering.sampling import grid_sample_coords, inside_grid

__all__ = ["VoxelOutputs", "LangOccNet", "LiftedPointReadout", "check_lifted_readout", "lifted_image_features",
           "query_volume", "resize_inputs", "voxel_positions"]


class VoxelOutputs:
    """Network outputs on the voxel grid: ``density`` [B, X, Y, Z] in [0, 1] and ``features`` [B, L, X, Y, Z] (a
    channels-last view: ``features.permute(0, 2, 3, 4, 1)`` is contiguous).

    ``VoxelOutputs(density, features)`` holds a dense feature volume. :class:`LangOccNet` returns the feature volume
    *factored* instead: ``basis`` [B, K + 1, X, Y, Z] (channels-last view) = the feature head's last hidden
    activations ``z`` (K channels) and a constant 1, ``projection`` = the head's output layer (``W`` [L, K], ``b``
    [L]), so ``psi = W z + b = [W | b] basis``. ``features`` is then computed densely on first access (and kept).
    Since ``psi`` is affine in the basis and the rendering weights sum over voxels, rendering commutes with it:
    ``sum_i w_i psi(p_i) = [W | b] sum_i w_i basis(p_i)``; :func:`langocc.rendering.render_outputs` renders the K + 1
    basis channels and applies :meth:`project` per ray, so the dense [L, X, Y, Z] volume and its gradient never
    exist in training. Assigning ``features`` replaces the factored form.

    ``VoxelOutputs(density, compute=f, inputs=(t, ...))`` holds a dense volume that is not formed until
    ``features`` is read: ``f()`` builds it then (under the forward's grad mode) and ``inputs`` are the tensors it is
    built from, which :meth:`is_finite` checks instead. A ``lifted_image_head`` model returns its (normalised, so
    not factored) volume this way: with ``model.lifted_readout: points`` neither the renderer nor the point queries
    read it, so a training step never forms it.
    """

    def __init__(self, density: torch.Tensor, features: Optional[torch.Tensor] = None, *,
                 basis: Optional[torch.Tensor] = None, projection: Optional[nn.Linear] = None,
                 compute: Optional[Callable[[], torch.Tensor]] = None, inputs: Sequence[torch.Tensor] = ()):
        if features is None and compute is None and (basis is None or projection is None):
            raise ValueError("VoxelOutputs needs features, compute, or basis and projection")
        self.density = density
        self.image_features: Optional[torch.Tensor] = None  # [B, N, L, h, w] of ``model.image_head`` (training aid)
        self.point_readout: Optional["LiftedPointReadout"] = None  # ``model.lifted_readout: points`` (query, render)
        self._features = features
        dense = features is not None or compute is not None
        self.basis = None if dense else basis
        self.projection = None if dense else projection
        self._compute = compute if features is None else None
        self._inputs = tuple(inputs) if self._compute is not None else ()
        self._grad_enabled = torch.is_grad_enabled()  # the lazy dense features follow the mode of the forward

    @property
    def features(self) -> torch.Tensor:
        if self._features is None:
            with torch.set_grad_enabled(self._grad_enabled):
                if self._compute is not None:
                    self._features = self._compute()
                else:
                    W = self.projection.weight
                    z = self.basis.permute(0, 2, 3, 4, 1)[..., :-1]  # (B, X, Y, Z, K)
                    self._features = self.projection(z.to(W.dtype)).permute(0, 4, 1, 2, 3)
            self._compute, self._inputs = None, ()
        return self._features

    @features.setter
    def features(self, value: torch.Tensor) -> None:
        self._features, self.basis, self.projection, self._compute, self._inputs = value, None, None, None, ()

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
        """No NaN / inf in the density and the feature volume (the basis and the projection when factored; the
        ``inputs`` of a volume not formed yet)."""
        with torch.no_grad():
            if not bool(torch.isfinite(self.density).all()):
                return False
            if self._features is None and self._compute is not None:
                return all(bool(torch.isfinite(t).all()) for t in self._inputs)
            if not self.factored:
                return bool(torch.isfinite(self._features).all())
            return all(bool(torch.isfinite(t).all()) for t in (self.basis, *self.projection.parameters()))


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


def check_lifted_readout(model_cfg: ModelConfig) -> None:
    """Raise ValueError unless ``model.lifted_readout`` is ``voxels``, or ``points`` on a model it applies to."""
    mode = model_cfg.lifted_readout
    if mode not in ("voxels", "points"):
        raise ValueError(f"model.lifted_readout must be 'voxels' or 'points', got {mode!r}")
    if mode == "points" and not (model_cfg.lifted_image_head and model_cfg.encoder == "voxel_sampling"):
        raise ValueError("model.lifted_readout=points reads the lifted 2D head at the points: it needs "
                         "model.lifted_image_head=true and model.encoder=voxel_sampling")


def query_volume(outputs: VoxelOutputs, points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Trilinear density [B, P] and features [B, P, L] at points [B, P, 3] (grid frame); the features come from
    ``outputs.point_readout`` where the forward set one (``model.lifted_readout: points``).

    Same lookup as the renderer: voxel centres at ``min + (idx + 0.5) voxel_size``, border values between the outer
    centres and the bounds, density 0 outside the bounds (features there are the border values).
    """
    dens = query_density(outputs.density, points, grid)
    if outputs.point_readout is not None:
        return dens, outputs.point_readout(points)
    g = grid_sample_coords(points.to(outputs.density.dtype), grid)[:, :, None, None, :]  # (B, P, 1, 1, 3)
    feats = F.grid_sample(outputs.features, g, mode="bilinear", padding_mode="border", align_corners=True)
    return dens, feats[:, :, :, 0, 0].transpose(1, 2)


def query_density(density: torch.Tensor, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Trilinear density [B, P] of the volume ``density`` [B, X, Y, Z] at points [B, P, 3] (grid frame), 0 outside
    the bounds: the density part of :func:`query_volume`, without touching the feature volume."""
    if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != density.shape[0]:
        raise ValueError(f"points must be [B={density.shape[0]}, P, 3], got {tuple(points.shape)}")
    pts = points.to(density.dtype)
    g = grid_sample_coords(pts, grid)[:, :, None, None, :]  # (B, P, 1, 1, 3)
    dens = F.grid_sample(density[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)
    return dens[:, 0, :, 0, 0] * inside_grid(pts, grid).to(pts.dtype)


def lifted_image_features(head_features: torch.Tensor, lifted: torch.Tensor, image_head: nn.Conv2d,
                          normalize: bool) -> torch.Tensor:
    """Voxel features with the 2D head's map of the lifted context added (``model.lifted_image_head``):

        psi = h + W_img c + b_img,   psi <- psi / |psi|  (normalize)

    head_features ``h`` [B, X, Y, Z, L] (the 3D feature head's output, channels-last); lifted ``c`` [B, C, X, Y, Z]
    (the encoder volume's context channels); image_head the 1x1 Conv2d C -> L. The map is linear, so for the
    voxel-sampling lifting (the mean over cameras of the bilinearly sampled maps) ``W_img c + b_img`` is the mean of
    the 2D head's predictions at the voxel's projections. Returns [B, L, X, Y, Z] (a channels-last view).
    """
    W = image_head.weight.view(image_head.out_channels, image_head.in_channels)
    psi = head_features + F.linear(lifted.permute(0, 2, 3, 4, 1).to(W.dtype), W, image_head.bias)
    if normalize:
        psi = F.normalize(psi, dim=-1)
    return psi.permute(0, 4, 1, 2, 3)


class LiftedPointReadout:
    """A ``lifted_image_head`` model's features at arbitrary points (``model.lifted_readout: points``):

        psi(x) = normalize(trilinear(h)(x) + W_img c(x) + b_img),
        c(x) = sum_n valid_n(x) bilinear(ctx_n, pi_n(x)) / max(1, sum_n valid_n(x))

    with ``pi_n`` camera n's projection and ``valid_n`` as in the voxel-sampling lifting
    (:func:`~langocc.model.voxel_sampling.project_to_cameras`). At a voxel centre ``c(x)`` is the lifted volume's
    value there, so ``psi`` equals the voxel volume's; between centres the lifted term is read at x's own pixels
    instead of interpolated from the centres' (whose pixels may show what lies beside or behind a thin object).

    head_features ``h`` [B, X, Y, Z, L] (channels-last); context maps [B, N, C, h, w]; K [B, N, 3, 3] at the
    network input size ``image_hw``; T_ego_cam [B, N, 4, 4].
    """

    def __init__(self, head_features: torch.Tensor, context: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor,
                 image_hw: tuple[int, int], image_head: nn.Conv2d, normalize: bool, grid: GridConfig):
        self.head_features, self.context, self.K, self.T_ego_cam = head_features, context, K, T_ego_cam
        self.image_hw, self.image_head, self.normalize, self.grid = tuple(image_hw), image_head, normalize, grid

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """Features [B, P, L] at points [B, P, 3] (ego frame of the forward's cameras)."""
        B = self.head_features.shape[0]
        if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != B:
            raise ValueError(f"points must be [B={B}, P, 3], got {tuple(points.shape)}")
        return torch.stack([self.sample(b, points[b]) for b in range(B)])

    def sample(self, b: int, points: torch.Tensor) -> torch.Tensor:
        """Features [P, L] of batch element ``b`` at its points [P, 3]."""
        h_pts, lifted = self.parts(b, points)
        psi = h_pts + lifted
        return F.normalize(psi, dim=-1) if self.normalize else psi

    def residual(self, b: int, points: torch.Tensor) -> torch.Tensor:
        """The 3D head's ``trilinear(h)(x)`` [P, L] at points [P, 3] of batch element ``b``."""
        h = self.head_features[b:b + 1].permute(0, 4, 1, 2, 3)  # (1, L, X, Y, Z)
        g = grid_sample_coords(points[None].to(h.dtype), self.grid)[:, :, None, None, :]
        return F.grid_sample(h, g, mode="bilinear", padding_mode="border", align_corners=True)[0, :, :, 0, 0].T

    def parts(self, b: int, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two terms of ``psi`` before normalisation at points [P, 3] of batch element ``b``: the 3D head's
        ``trilinear(h)(x)`` and the lifted 2D head's ``W_img c(x) + b_img``, [P, L] each."""
        h_pts = self.residual(b, points)
        uv, valid = project_to_cameras(points.to(self.K.dtype), self.K[b:b + 1], self.T_ego_cam[b:b + 1],
                                       self.image_hw)
        c = sample_camera_features(self.context[b:b + 1], uv, valid, self.image_hw)[0, :-1].T  # (P, C)
        W = self.image_head.weight.view(self.image_head.out_channels, self.image_head.in_channels)
        return h_pts, F.linear(c.to(W.dtype), W, self.image_head.bias)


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
        self.encoder = build_encoder(model_cfg, grid)
        n_pos = 3 if model_cfg.position_channels else 0
        self.decoder = Decoder3D(self.encoder.out_channels + n_pos, tuple(model_cfg.decoder_channels),
                                 model_cfg.decoder_out)
        self.register_buffer("positions", voxel_positions(grid.shape) if n_pos else None, persistent=False)
        c = model_cfg.decoder_out
        self.density_head = DensityHead(c, model_cfg.head_hidden, model_cfg.head_layers)
        if model_cfg.rgb_head:
            self.feature_head = SHColorHead(c, model_cfg.head_hidden, model_cfg.head_layers, model_cfg.sh_degree)
            self.feature_dim = 3 * sh_n_coeffs(model_cfg.sh_degree)
        else:
            self.feature_head = LanguageHead(c, model_cfg.head_hidden, model_cfg.head_layers, model_cfg.feature_dim,
                                             bounded=model_cfg.unit_features)
            self.feature_dim = model_cfg.feature_dim
        self.image_head: Optional[nn.Conv2d] = None
        if model_cfg.image_head:
            if model_cfg.rgb_head:
                raise ValueError("model.image_head predicts teacher features: it cannot be combined with rgb_head")
            if not hasattr(self.encoder, "encode"):
                raise ValueError(f"model.image_head needs an encoder with encode() -> (volume, context maps); "
                                 f"{model_cfg.encoder!r} has none")
            self.image_head = nn.Conv2d(model_cfg.lift_channels, self.feature_dim, 1)
        if model_cfg.lifted_image_head and self.image_head is None:
            raise ValueError("model.lifted_image_head adds model.image_head's map to the voxels: it needs "
                             "model.image_head=true")
        check_lifted_readout(model_cfg)
        self._last: Optional[VoxelOutputs] = None

    def forward(self, images: torch.Tensor, K: torch.Tensor, T_ego_cam: torch.Tensor, *,
                image_only: bool = False, n_frames: int = 1):
        """images [B, N, 3, H, W] float in [0, 1]; K [B, N, 3, 3] at (H, W); T_ego_cam [B, N, 4, 4] camera ->
        ego(t0). Returns :class:`VoxelOutputs`; with ``image_only`` the 2D path alone: the 2D head's maps
        ``image_head(context)`` [B, N, L, h, w] (no lifting, no 3D; ``train.image_only``).

        ``n_frames`` F (``data.num_input_frames``): the N cameras are those of F keyframes, the current keyframe's
        N / F first, then the previous keyframes' (t-1, t-2, ...), every pose in ego(t0): the encoder lifts all
        of them (the paper's temporal input), a points readout averages over all of them, and
        ``image_features`` holds the current keyframe's cameras only (the ones with teacher maps)."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N, 3, H, W], got {tuple(images.shape)}")
        B, N = images.shape[:2]
        if K.shape != (B, N, 3, 3) or T_ego_cam.shape != (B, N, 4, 4):
            raise ValueError(f"K must be [{B},{N},3,3] and T_ego_cam [{B},{N},4,4], got {tuple(K.shape)}, "
                             f"{tuple(T_ego_cam.shape)}")
        if n_frames < 1 or N % n_frames:
            raise ValueError(f"n_frames={n_frames} must divide the {N} cameras (keyframes x cameras per keyframe)")
        images, K = resize_inputs(images.float(), K.float(), tuple(self.cfg.image_size))
        if image_only:
            if self.image_head is None:
                raise ValueError("image_only needs model.image_head: true")
            f = self.image_head(self.encoder.context_maps(images).flatten(0, 1))
            return f.view(B, N, *f.shape[1:])
        context = None
        frames = {} if n_frames == 1 else {"n_frames": n_frames}  # encoders of one keyframe need not take it
        if self.image_head is not None:
            vox, context = self.encoder.encode(images, K, T_ego_cam.float(), **frames)  # context: (B, N, C, h, w)
        else:
            vox = self.encoder(images, K, T_ego_cam.float(), **frames)  # (B, C, X, Y, Z)
        lifted = vox[:, :self.cfg.lift_channels] if self.cfg.lifted_image_head else None  # the context channels
        if self.positions is not None:
            vox = torch.cat([vox, self.positions.to(vox.dtype).expand(vox.shape[0], -1, -1, -1, -1)], dim=1)
        hidden = self.decoder(vox).permute(0, 2, 3, 4, 1)  # (B, X, Y, Z, C) channels-last
        density = self.density_head(hidden)  # (B, X, Y, Z)
        z = self.feature_head.hidden(hidden)  # (B, X, Y, Z, K): the feature head up to its output layer
        if self.cfg.lifted_image_head:
            head = self.feature_head.projection(z)
            img, unit, dev = self.image_head, self.cfg.unit_features, images.device.type
            amp = (torch.get_autocast_dtype(dev), torch.is_autocast_enabled(dev))  # the forward's, for the volume

            def dense() -> torch.Tensor:
                with torch.autocast(dev, dtype=amp[0], enabled=amp[1]):
                    return lifted_image_features(head, lifted, img, normalize=unit)
            out = VoxelOutputs(density, compute=dense, inputs=(head, lifted, *img.parameters()))  # formed where read
            if self.cfg.lifted_readout == "points":
                out.point_readout = LiftedPointReadout(head, context, K, T_ego_cam.float(), images.shape[-2:],
                                                       self.image_head, self.cfg.unit_features, self.grid)
        else:
            basis = torch.cat([z, z.new_ones(z.shape[:-1] + (1,))], dim=-1).permute(0, 4, 1, 2, 3)  # (B, K+1, X, Y, Z)
            out = VoxelOutputs(density, basis=basis, projection=self.feature_head.projection)  # features: lazy, dense
        if context is not None:
            current = context[:, :N // n_frames]  # the current keyframe's cameras
            f = self.image_head(current.flatten(0, 1))
            out.image_features = f.view(B, current.shape[1], *f.shape[1:])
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
