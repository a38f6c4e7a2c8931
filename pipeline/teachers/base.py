"""The teacher interface: images -> dense L2-normalised (h, w, L) feature maps, plus the text encoder of that space.

A teacher works in two steps so the extraction loop can overlap CPU work with the forward pass:

* :meth:`Teacher.prepare` (thread-safe, CPU, runs in a prefetch thread): one decoded view -> the teacher's input
  (resized / normalised image tensor, instance ids, ...).
* :meth:`Teacher.forward` (the compute, main thread): a list of prepared inputs -> ``(B, h, w, L)`` float32 maps,
  L2-normalised per cell, at the teacher's *native* stride.

Map convention (docs/design.md): a map of size (h, w) covers the whole image; cell (i, j) is centred at image pixel
``((j + 0.5) W / w - 0.5, (i + 0.5) H / h - 0.5)``; the dense per-pixel feature is the bilinear interpolation of the
map at the pixel (``align_corners=False``), L2-normalised. The teacher records ``teacher_id``, ``version`` and ``L``
(``feature_dim``) in every cache it writes.
"""
from __future__ import annotations

import abc
import hashlib
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np


@dataclass
class TeacherView:
    """One camera image handed to a teacher (decoded, original resolution)."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    key: str  # stable id of the view ("scene/sample_token/CAM_X"): seeds any per-view randomness
    instance_ids: Optional[np.ndarray] = None  # (H, W) uint16 instance id per pixel (synthetic worlds), 0 = sky
    extras: dict = field(default_factory=dict)


def stable_seed(*parts: Any) -> int:
    """A 63-bit seed from a tuple of values (sha256 of their repr): same inputs -> same seed, in every process."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little") >> 1


def l2_normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """x / max(|x|_2, eps) along ``axis``."""
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), eps)


class Teacher(abc.ABC):
    """A dense vision-language teacher (see module docstring)."""

    #: registry name, e.g. "maskclip" / "oracle"
    name: str = ""

    @property
    @abc.abstractmethod
    def teacher_id(self) -> str:
        """Identifies the feature space, e.g. ``"maskclip:ViT-B-16:<weights sha>"``; queries must match it."""

    @property
    @abc.abstractmethod
    def version(self) -> str:
        """Implementation version of the feature extraction (changes when the maps would change)."""

    @property
    @abc.abstractmethod
    def feature_dim(self) -> int:
        """L."""

    @property
    def requires_instances(self) -> bool:
        """True if :meth:`prepare` needs ``TeacherView.instance_ids`` (synthetic worlds only)."""
        return False

    @abc.abstractmethod
    def config_dict(self) -> dict:
        """JSON-able options that rebuild this teacher with :func:`langocc.pipeline.teachers.build_teacher`."""

    def begin_scene(self, scene_info) -> None:
        """Called before the views of a scene (``pipeline.records.SceneInfo``); default: nothing."""

    @abc.abstractmethod
    def map_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """Native map size (h, w) for an input image of size (H, W)."""

    @abc.abstractmethod
    def prepare(self, view: TeacherView) -> Any:
        """CPU preprocessing of one view (thread-safe)."""

    @abc.abstractmethod
    def forward(self, prepared: Sequence[Any]) -> np.ndarray:
        """(B, h, w, L) float32 L2-normalised maps of a batch of prepared views."""

    def encode_images(self, views: Sequence[TeacherView]) -> np.ndarray:
        """prepare + forward: (B, h, w, L) float32 maps (all views of one size)."""
        return self.forward([self.prepare(v) for v in views])

    @abc.abstractmethod
    def encode_text_raw(self, texts: Sequence[str]) -> np.ndarray:
        """(P, L) float32 L2-normalised embeddings of the texts as given (no templates)."""

    @property
    @abc.abstractmethod
    def templates(self) -> list[str]:
        """Prompt templates averaged by :meth:`encode_text`."""

    def encode_text(self, prompts: Sequence[str], batch_size: int = 256) -> np.ndarray:
        """(P, L) float32 text embeddings, templates averaged.

        ``e(p) = normalize(mean_t normalize(f(t.format(p))))`` over the teacher's templates t.
        """
        templates = self.templates
        texts = [t.format(p) for p in prompts for t in templates]
        out = []
        for i in range(0, len(texts), batch_size):
            out.append(self.encode_text_raw(texts[i:i + batch_size]))
        emb = np.concatenate(out, 0).reshape(len(prompts), len(templates), -1)
        return l2_normalize(l2_normalize(emb).mean(1)).astype(np.float32)
