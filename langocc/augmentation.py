"""Training-time augmentation of a sample, as in BEVDet / BEVStereo, the code base of the authors' model
(their config: resize -0.06..0.11, rotation +-5.4 deg, horizontal flip; BEV flip with p = 0.5).

**IDA** (image-data augmentation), one draw per camera. A pixel ``u`` (homogeneous, pixel-centre convention:
pixel ``i`` covers ``[i - 0.5, i + 0.5]``) of the ``H x W`` input image moves to ``A u`` in the augmented image of
the same size, with the affine

    A = Rot(theta) @ Flip @ Crop @ Scale,
    Scale: u -> s (u + 0.5) - 0.5,  s = 1 + U(r0, r1)
    Crop:  u -> u - (o_x, o_y),      o_x ~ U(0, sW - W) (centred when s < 1), o_y = sH - H (the bottom rows stay)
    Flip:  u_x -> (W - 1) - u_x      (with probability 1/2 when enabled)
    Rot:   u -> R(theta) (u - c) + c, c = ((W - 1) / 2, (H - 1) / 2), theta ~ U(-rot, rot).

Since the last row of ``A`` is ``[0, 0, 1]``, a camera point ``x`` that projected to ``K x / z`` now projects to
``A K x / z``: the augmented intrinsics are ``K' = A K`` (a general 3x3 whose first two rows may mix; the lifting
inverts it, so it does not assume the pinhole form). The rays and their teacher targets are untouched: they live in
the ego frame, not in the input images.

**BDA** (BEV-data augmentation), one draw per sample: the ego frame is mirrored, ``F = diag(f_x, f_y, 1)``,
``f ~ {1, -1}`` each with probability 1/2. Everything three-dimensional goes through ``F``: camera poses
``T_ego_cam -> diag(F, 1) T_ego_cam``, ray origins and directions, and label volumes, which are flipped along each
mirrored axis (this needs a grid symmetric about 0 in that axis, :func:`check_bda_grid`). The images are not
flipped, so the network sees a mirrored world through unchanged pictures, as in BEVDet; rendered depths and
distances are unchanged (``F`` is an isometry).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from langocc.errors import ConfigError


@dataclass(frozen=True)
class BdaFlip:
    """The BEV flip of one sample: ``flip_x`` mirrors x (-> -x), ``flip_y`` mirrors y."""

    flip_x: bool = False
    flip_y: bool = False

    @property
    def matrix(self) -> np.ndarray:
        """``F`` (3, 3) float64 = diag(-1 if flip_x, -1 if flip_y, 1)."""
        return np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0])

    @property
    def identity(self) -> bool:
        return not (self.flip_x or self.flip_y)


def ida_matrix(rng: np.random.Generator, image_hw: Sequence[int], *, resize: Sequence[float] = (0.0, 0.0),
               rotate_deg: float = 0.0, flip: bool = False) -> np.ndarray:
    """One draw of the IDA affine ``A`` (3, 3) float64 for an ``image_hw`` = (H, W) input (module docstring):
    ``s = 1 + U(resize)``, horizontal flip with probability 1/2 when ``flip``, ``theta ~ U(+-rotate_deg)``."""
    H, W = (int(v) for v in image_hw)
    lo, hi = (float(v) for v in resize)
    s = 1.0 + (rng.uniform(lo, hi) if hi > lo else lo)
    ox = rng.uniform(0.0, s * W - W) if s > 1.0 else 0.5 * (s * W - W)
    oy = s * H - H
    flipped = bool(flip) and bool(rng.random() < 0.5)
    theta = np.deg2rad(rng.uniform(-rotate_deg, rotate_deg)) if rotate_deg > 0 else 0.0
    scale = np.array([[s, 0.0, 0.5 * s - 0.5 - ox], [0.0, s, 0.5 * s - 0.5 - oy], [0.0, 0.0, 1.0]])
    mirror = np.array([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) if flipped else np.eye(3)
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    cos, sin = np.cos(theta), np.sin(theta)
    R = np.array([[cos, -sin], [sin, cos]])
    rot = np.eye(3)
    rot[:2, :2] = R
    rot[:2, 2] = c - R @ c
    return rot @ mirror @ scale


def warp_image(image: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) resampled so that the content at pixel ``u`` moves to ``A u`` (bilinear, zero
    padding), same size and dtype. ``A`` (3, 3) in that image's pixel-centre coordinates."""
    h, w = image.shape[:2]
    return cv2.warpAffine(image, np.asarray(A, np.float64)[:2], (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def draw_bda(rng: np.random.Generator, enabled: bool) -> BdaFlip:
    """One BEV flip: x and y each mirrored with probability 1/2 when ``enabled`` (always identity otherwise)."""
    if not enabled:
        return BdaFlip()
    fx, fy = rng.random(2) < 0.5
    return BdaFlip(bool(fx), bool(fy))


def flip_pose(T: np.ndarray, flip: BdaFlip) -> np.ndarray:
    """``diag(F, 1) @ T`` for poses ``T`` (..., 4, 4) that map into the ego frame."""
    G = np.eye(4)
    G[:3, :3] = flip.matrix
    return (G @ np.asarray(T, np.float64)).astype(np.asarray(T).dtype)


def flip_vectors(v: np.ndarray, flip: BdaFlip) -> np.ndarray:
    """``F v`` for points or directions ``v`` (..., 3) in the ego frame."""
    return (np.asarray(v) * np.diag(flip.matrix)).astype(np.asarray(v).dtype)


def flip_volume(volume: np.ndarray, flip: BdaFlip) -> np.ndarray:
    """A label volume (X, Y, Z, ...) of a grid symmetric about 0 in each mirrored axis, flipped along x / y."""
    axes = tuple(a for a, f in ((0, flip.flip_x), (1, flip.flip_y)) if f)
    return np.ascontiguousarray(np.flip(volume, axis=axes)) if axes else volume


def check_bda_grid(bounds: Sequence[float], where: str = "data.augment.bda_flip") -> None:
    """ConfigError unless the grid is symmetric about 0 in x and y (the mirrored axes), to one part in 10^6."""
    b = [float(v) for v in bounds]
    for axis, name in ((0, "x"), (1, "y")):
        if abs(b[axis] + b[axis + 3]) > 1e-6 * max(1.0, abs(b[axis + 3])):
            raise ConfigError(f"{where}: the grid must be symmetric about 0 in {name} to be mirrored, got bounds "
                              f"{b[axis]}..{b[axis + 3]}")


def augment_inputs(images: np.ndarray, K: np.ndarray, rng: np.random.Generator, *, resize: Sequence[float],
                   rotate_deg: float, flip: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IDA of one sample's input cameras: images (N, H, W, 3) uint8 and K (N, 3, 3) -> warped images, ``A K`` and
    the affines A (N, 3, 3) float64. One :func:`ida_matrix` per camera."""
    out_images, out_K, affines = [], [], []
    hw = images.shape[1:3]
    for n in range(len(images)):
        A = ida_matrix(rng, hw, resize=resize, rotate_deg=rotate_deg, flip=flip)
        out_images.append(warp_image(images[n], A))
        out_K.append(A @ np.asarray(K[n], np.float64))
        affines.append(A)
    return np.stack(out_images), np.stack(out_K).astype(np.asarray(K).dtype), np.stack(affines)
