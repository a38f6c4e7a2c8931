"""Scoring voxel and point features against text embeddings (the inference rules of the paper, section Inference).

Shapes: N voxels or points, L feature dim (teacher L or reduced L'), P vocabulary prompts.

* Zero-shot semantic occupancy (:func:`classify_voxels`): ``label(v) = occ3d(argmax_p <f_v / |f_v|, t_p>)``,
  then ``label(v) = 17`` (free) where ``density(v) < tau``. Prompts of the vocabulary classes ``background``
  (incl. ``sky``) map to Occ3D 0 'others' (:func:`prompt_labels`).
* Retrieval (:func:`text_similarity`): ``cos(f_n, t) = <f_n / |f_n|, t / |t|>``; the retrieval score is
  ``(cos + 1) / 2`` (:func:`langocc.metrics.similarity_to_score`).
* Teacher projection baseline (:func:`project_teacher_onto_points`): each LiDAR point (ego frame of the
  keyframe) is projected into every camera of the keyframe; its feature is the mean of the teacher features
  sampled at the pixels of the cameras that see it (re-normalised).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from langocc.config import GridConfig
from langocc.geometry import invert_transform, project_points, transform_points
from langocc.geometry import voxel_centres as geometry_voxel_centres
from langocc.metrics.occupancy import FREE_CLASS
from langocc.vocabulary import OCC3D_CLASS_NAMES, Vocabulary, load_vocabulary

BACKGROUND_CLASSES = ("background", "sky")
"""Vocabulary classes scored as Occ3D 0 'others'."""


def voxel_centres(grid: GridConfig) -> np.ndarray:
    """Centres ``min + (idx + 0.5) * voxel_size`` of every voxel, (X, Y, Z, 3) float32 in the grid (ego) frame."""
    return geometry_voxel_centres(grid.bounds, grid.shape).astype(np.float32)


def prompt_labels(class_names: Sequence[str], vocabulary: Optional[Vocabulary] = None) -> np.ndarray:
    """Occ3D label (0..16) of each prompt, from the vocabulary class name of the prompt.

    A class listed in ``vocabulary`` uses its ``occ3d_index``; otherwise an Occ3D class name maps to its index and
    ``background`` / ``sky`` to 0. Unknown names raise ValueError.
    """
    vocabulary = vocabulary or load_vocabulary()
    by_name = {c.name: c.occ3d_index for c in vocabulary.classes}
    out = []
    for name in class_names:
        if name in by_name:
            out.append(by_name[name])
        elif name in OCC3D_CLASS_NAMES:
            out.append(OCC3D_CLASS_NAMES.index(name))
        elif name in BACKGROUND_CLASSES:
            out.append(0)
        else:
            raise ValueError(f"vocabulary class {name!r} has no Occ3D label")
    return np.asarray(out, dtype=np.int64)


@torch.no_grad()
def sample_volume(volume: torch.Tensor, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Trilinear sample of a voxel volume at points (the rendering module's grid convention).

    Args:
        volume: [C, X, Y, Z] (or [X, Y, Z]) on any device.
        points: (N, 3) in the grid frame; points outside the bounds get the border voxel's value
            (``grid.lookup: centres``) or fade to 0 (``bounds``, zero padding).
        grid: the volume's grid (its ``lookup`` as the model's renderer).
    Returns:
        (N, C) (or (N,)) values; at voxel centres exactly the voxel values.
    """
    from langocc.rendering.sampling import grid_padding, grid_sample_coords

    squeeze = volume.dim() == 3
    vol = volume[None] if squeeze else volume
    assert vol.dim() == 4 and tuple(vol.shape[1:]) == tuple(grid.shape), f"volume {tuple(volume.shape)} vs grid {grid.shape}"
    pts = points.to(device=vol.device, dtype=vol.dtype)
    g = grid_sample_coords(pts, dataclasses.replace(grid, lookup="centres")).view(1, 1, 1, -1, 3)  # readout: centres
    out = F.grid_sample(vol[None], g, mode="bilinear", padding_mode=grid_padding(grid), align_corners=True)  # [1,C,1,1,N]
    out = out.view(vol.shape[0], -1).T
    return out[:, 0] if squeeze else out


@torch.no_grad()
def text_similarity(features: torch.Tensor, text: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """Cosine similarity (N, P) of features (N, L) and text embeddings (P, L) (both normalised here)."""
    t = F.normalize(text.to(features.device, torch.float32), dim=-1)
    out = [F.normalize(features[i : i + chunk].float(), dim=-1) @ t.T for i in range(0, features.shape[0], chunk)]
    return torch.cat(out) if out else features.new_zeros((0, text.shape[0]))


@torch.no_grad()
def classify_voxels(
    features: torch.Tensor,
    density: torch.Tensor,
    text_embeddings: torch.Tensor,
    prompt_label: torch.Tensor | np.ndarray,
    tau: float = 0.1,
    chunk: int = 65536,
) -> torch.Tensor:
    """Occ3D label per voxel: best prompt's class, or 17 free where density < tau.

    Args:
        features: (N, L) voxel language features.
        density: (N,) density in [0, 1].
        text_embeddings: (P, L) prompt embeddings.
        prompt_label: (P,) Occ3D label 0..16 of each prompt.
        tau: free-space threshold.
    Returns:
        (N,) int64 labels in 0..17.
    """
    if features.shape[0] != density.shape[0]:
        raise ValueError(f"features ({features.shape[0]}) and density ({density.shape[0]}) differ in length")
    if features.shape[1] != text_embeddings.shape[1]:
        raise ValueError(f"feature dim {features.shape[1]} != text embedding dim {text_embeddings.shape[1]}")
    plabel = torch.as_tensor(np.asarray(prompt_label), dtype=torch.int64, device=features.device)
    t = F.normalize(text_embeddings.to(features.device, torch.float32), dim=-1)
    best = torch.cat(
        [(F.normalize(features[i : i + chunk].float(), dim=-1) @ t.T).argmax(dim=1) for i in range(0, features.shape[0], chunk)]
    ) if features.shape[0] else torch.zeros(0, dtype=torch.int64, device=features.device)
    labels = plabel[best]
    return torch.where(density.to(features.device) < tau, torch.full_like(labels, FREE_CLASS), labels)


@torch.no_grad()
def prompt_score_volume(features: torch.Tensor, text_embeddings: torch.Tensor) -> torch.Tensor:
    """Dot products of every voxel feature with every prompt: ``S[b, p] = <V_psi[b], t_p / |t_p|>``.

    Args:
        features: [B, L, X, Y, Z] voxel language features.
        text_embeddings: (P, L).
    Returns:
        [B, P, X, Y, Z] float32 (contiguous).

    Why: trilinear interpolation is linear, so the interpolated score equals the score of the interpolated
    feature, ``interp(S)_p = <interp(V_psi), t_p>``; and the cosine of the interpolated feature differs from it
    only by the factor ``1 / |interp(V_psi)|``, common to all prompts, so
    ``argmax_p cos(interp(V_psi), t_p) = argmax_p interp(S)_p``. Querying S (P channels) instead of V_psi
    (L channels) gives the same labels at a fraction of the cost.
    """
    t = F.normalize(text_embeddings.to(features.device, torch.float32), dim=-1)
    return torch.einsum("blxyz,pl->bpxyz", features.float(), t).contiguous()


@torch.no_grad()
def labels_from_scores(scores: torch.Tensor, density: torch.Tensor, prompt_label: torch.Tensor | np.ndarray,
                       tau: float = 0.1) -> torch.Tensor:
    """Occ3D label per point from prompt scores (N, P): ``occ3d(argmax_p S_p)``, 17 where density < tau."""
    plabel = torch.as_tensor(np.asarray(prompt_label), dtype=torch.int64, device=scores.device)
    labels = plabel[scores.argmax(dim=1)] if scores.shape[0] else torch.zeros(0, dtype=torch.int64, device=scores.device)
    return torch.where(density.to(scores.device) < tau, torch.full_like(labels, FREE_CLASS), labels)


def project_teacher_onto_points(
    points_ego: np.ndarray,
    T_world_ego_ref: np.ndarray,
    cameras: Sequence,
    min_depth: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Teacher 2D features at the projections of 3D points (the MaskCLIP-onto-LiDAR baseline).

    A point p (ego frame at the keyframe LiDAR time, ``T_world_ego_ref``) goes into camera c by
    ``p_cam = inv(T_ego_cam) inv(T_world_ego(t_c)) T_world_ego_ref p``; it is seen when ``z > min_depth`` and its
    pixel lies in the image. Its feature is ``normalize(mean_c features_at_c(uv_c))`` over the cameras that see it.

    Args:
        points_ego: (N, 3).
        T_world_ego_ref: (4, 4).
        cameras: objects with ``image`` (H, W, 3), ``K`` (3, 3) at image size, ``T_world_ego``, ``T_ego_cam`` and
            ``features_at(uv (M, 2)) -> (M, L)`` (the feature cache's CachedCamera).
    Returns:
        features (N, L) float32 (zeros where unseen) and seen (N,) bool.
    """
    points_ego = np.asarray(points_ego, dtype=np.float64)
    n = points_ego.shape[0]
    acc: Optional[np.ndarray] = None
    count = np.zeros(n, dtype=np.int64)
    p_world = transform_points(np.asarray(T_world_ego_ref, dtype=np.float64), points_ego)
    for cam in cameras:
        T_cam_world = invert_transform(np.asarray(cam.T_world_ego) @ np.asarray(cam.T_ego_cam))
        uv, z = project_points(cam.K, transform_points(T_cam_world, p_world))
        h, w = np.asarray(cam.image).shape[:2]
        ok = (z > min_depth) & np.isfinite(uv).all(axis=1)
        ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        if not ok.any():
            continue
        f = np.asarray(cam.features_at(uv[ok].astype(np.float32)), dtype=np.float32)
        if acc is None:
            acc = np.zeros((n, f.shape[1]), dtype=np.float32)
        acc[ok] += f
        count[ok] += 1
    if acc is None:
        raise ValueError("no point is seen by any camera")
    seen = count > 0
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(norm > 0, acc / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
    return acc, seen
