"""A trained model on cached keyframes: load it, run it on one keyframe, read it at points.

The model input is built from the cache exactly as in training (:mod:`langocc.pipeline.formats.model_input`);
one forward pass gives the density and language voxel volumes, which are then read (trilinear,
:meth:`LangOccNet.query`) wherever the evaluation needs them: Occ3D voxel centres or LiDAR points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from langocc.config import ExperimentConfig
from langocc.pipeline.eval_scoring import labels_from_scores, prompt_score_volume


def load_for_inference(checkpoint: Path, device: str = "cpu", use_ema: bool = True):
    """``(model, config, state)`` from a checkpoint, on ``device``, eval mode (EMA weights when present)."""
    from langocc.pipeline.formats.checkpoint import load_model

    model, cfg, state = load_model(Path(checkpoint), map_location="cpu", use_ema=use_ema)
    return model.to(device).eval(), cfg, state


@torch.no_grad()
def predict_keyframe(model, cfg: ExperimentConfig, keyframe, device: str = "cpu", previous=()):
    """VoxelOutputs of one cached keyframe. ``previous``: the cached keyframes t-1, t-2, ... that the encoder also
    sees (``data.num_input_frames`` - 1 of them, :func:`~langocc.pipeline.formats.model_input.input_keyframes`)."""
    from langocc.pipeline.formats.model_input import frames_kwargs, model_input_tensors

    images, K, T = model_input_tensors(keyframe, tuple(cfg.model.image_size), previous)
    return model(images.to(device), K.to(device), T.to(device), **frames_kwargs(1 + len(previous)))


@torch.no_grad()
def query_points(model, outputs, points: np.ndarray, device: str = "cpu", chunk: int = 65536):
    """(density (N,), features (N, L)) of the model at points (N, 3) in ego(t0), trilinear."""
    dens, feats = [], []
    pts = torch.from_numpy(np.asarray(points, dtype=np.float32)).to(device)
    for i in range(0, pts.shape[0], chunk):
        d, f = model.query(pts[None, i : i + chunk], outputs)
        dens.append(d[0])
        feats.append(f[0])
    return torch.cat(dens), torch.cat(feats)


@torch.no_grad()
def classify_points(model, outputs, points: np.ndarray, prompt_emb: torch.Tensor, prompt_label: np.ndarray,
                    device: str = "cpu", chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """(Occ3D label of the best prompt (N,) uint8, density (N,) float32) at points (N, 3).

    The model is queried on the prompt-score volume ``S = <V_psi, t_p>`` (:func:`prompt_score_volume`; the same
    argmax as scoring the interpolated features, with P instead of L channels). The label ignores density; apply
    tau with ``where(d < tau, 17, label)``.
    """
    from langocc.model import VoxelOutputs

    scores = VoxelOutputs(density=outputs.density, features=prompt_score_volume(outputs.features, prompt_emb))
    labels, dens = [], []
    for i in range(0, points.shape[0], chunk):
        d, s = query_points(model, scores, points[i : i + chunk], device, chunk)
        labels.append(labels_from_scores(s, d, prompt_label, tau=-1.0).cpu().numpy().astype(np.uint8))
        dens.append(d.float().cpu().numpy())
    if not labels:
        return np.zeros(0, np.uint8), np.zeros(0, np.float32)
    return np.concatenate(labels), np.concatenate(dens)


@torch.no_grad()
def save_render_pca(outputs, cfg: ExperimentConfig, keyframe, path: Path, device: str = "cpu", title: str = "") -> Path:
    """Render the voxel features into each camera at the teacher map's cell centres; PNG of the PCA of both."""
    from langocc.pipeline.viz import save_feature_pca
    from langocc.rendering import camera_to_reference, rays_from_pixels, render_with_config

    images, teacher, rendered, names = [], [], [], []
    for cam in keyframe.cameras:
        fmap = cam.feature_map()
        h, w = fmap.shape[:2]
        H, W = cam.image.shape[:2]
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        uv = np.stack([(jj + 0.5) * W / w - 0.5, (ii + 0.5) * H / h - 0.5], axis=-1).reshape(-1, 2)
        T_ref_cam = camera_to_reference(keyframe.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)

        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.asarray(x, dtype=np.float32)).to(device)

        o, d, _ = rays_from_pixels(tensor(uv), tensor(cam.K), tensor(T_ref_cam))
        res = render_with_config(outputs.density[0], outputs.features[0], o, d, cfg.grid, cfg.render, training=False)
        rendered.append(res.features.float().cpu().numpy().reshape(h, w, -1))
        teacher.append(fmap)
        images.append(cam.image)
        names.append(cam.name)
    return save_feature_pca(images, teacher, rendered, names, path, title=title)

