"""Keyframe -> network input: what training, evaluation and queries feed :class:`langocc.model.LangOccNet`.

A keyframe's model input is its cameras' images resized to ``model.image_size``, their intrinsics ``K`` at that size
and ``T_ego0_cam = inv(T_world_ego(t0 LiDAR)) T_world_ego(t_cam) T_ego_cam`` (camera -> ego frame of the keyframe's
LiDAR sweep). With ``data.num_input_frames`` F > 1 the previous F - 1 keyframes' cameras follow the keyframe's own,
posed in the same ego(t0) (:func:`input_keyframes`, ``LangOccNet.forward(..., n_frames=F)``).

The keyframes are any objects with the feature-cache reader's attributes: ``cameras`` (each with ``image``, ``K``,
``T_world_ego``, ``T_ego_cam``) and ``T_world_ego_lidar``.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch

from langocc.geometry import scale_intrinsics
from langocc.rendering.rays import camera_to_reference

__all__ = ["input_keyframes", "frames_kwargs", "model_inputs", "model_input_tensors"]


def input_keyframes(keyframes: Sequence, index: int, n_frames: int) -> list:
    """The keyframes the encoder sees for keyframe ``index`` of a scene (``data.num_input_frames`` = F): the
    keyframe itself, then t-1, ..., t-F+1, clamped at the scene's first keyframe (the first keyframes repeat it,
    as the rendering horizon clamps at the scene's ends)."""
    if n_frames < 1:
        raise ValueError(f"data.num_input_frames must be >= 1, got {n_frames}")
    return [keyframes[max(0, index - k)] for k in range(n_frames)]


def frames_kwargs(n_frames: int) -> dict:
    """The keyword for ``LangOccNet.forward`` of an input of ``n_frames`` keyframes: ``{"n_frames": F}`` for F > 1,
    none for one keyframe (a model of one keyframe, e.g. a custom ``model_factory``'s, need not take it)."""
    return {"n_frames": n_frames} if n_frames > 1 else {}


def model_inputs(keyframe, image_size: tuple[int, int], previous: Sequence = ()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keyframe's cameras as network input: images (N, H, W, 3) uint8 resized to ``image_size`` = (H, W)
    (cv2 INTER_AREA), K (N, 3, 3) rescaled to that size (pixel-centre convention,
    :func:`langocc.geometry.scale_intrinsics`), and T_ego0_cam (N, 4, 4).

    ``previous`` keyframes (``data.num_input_frames`` > 1, :func:`input_keyframes` without the first) append their
    cameras after the keyframe's own, posed in the keyframe's ego frame:
    ``T_ego0_cam = inv(T_world_ego(t0 LiDAR)) T_world_ego(t_cam) T_ego_cam``."""
    H, W = image_size
    images, Ks, Ts = [], [], []
    for cam in [c for kf in (keyframe, *previous) for c in kf.cameras]:
        img = np.asarray(cam.image)
        h, w = img.shape[:2]
        if (h, w) != (H, W):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if H < h else cv2.INTER_LINEAR)
            K = scale_intrinsics(cam.K, W / w, H / h)
        else:
            K = np.asarray(cam.K, dtype=np.float64)
        images.append(img)
        Ks.append(K)
        Ts.append(camera_to_reference(keyframe.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam))
    return (np.stack(images).astype(np.uint8), np.stack(Ks).astype(np.float32), np.stack(Ts).astype(np.float32))


def model_input_tensors(keyframe, image_size: tuple[int, int], previous: Sequence = ()
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`model_inputs` of one keyframe (and its ``previous`` ones) as a batch of one for the network:
    images [1, N, 3, H, W] float in [0, 1], K [1, N, 3, 3], T_ego0_cam [1, N, 4, 4]."""
    images, K, T = model_inputs(keyframe, image_size, previous)
    return (torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)[None], torch.from_numpy(K)[None],
            torch.from_numpy(T)[None])
