"""Compact storage of teacher maps and reading features back (pure functions).

``int8_map``: per-cell symmetric int8 quantisation of an L2-normalised (h, w, L) map,

    s_c = max_l |x_cl| / 127,    q_cl = round(x_cl / s_c)  in [-127, 127],    x^_cl = q_cl s_c

so the stored cell has cosine > 0.9999 to the exact one for L >= 64 (the error per entry is <= s_c / 2).

Sampling (docs/design.md map convention): pixel (u, v) of an H x W image sits at continuous cell coordinates
``x = (u + 0.5) w / W - 0.5``, ``y = (v + 0.5) h / H - 0.5`` (clamped to the map: border replicate), and the
feature is the bilinear blend of the 4 neighbouring cells, L2-normalised (same as
``F.interpolate(map, (H, W), mode="bilinear", align_corners=False)`` at integer pixels).
"""
from __future__ import annotations

import numpy as np


def quantize_int8(fmap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, L) float -> (codes (h, w, L) int8, scales (h, w) float32)."""
    fmap = np.asarray(fmap, dtype=np.float32)
    scale = np.abs(fmap).max(-1) / 127.0
    scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
    codes = np.clip(np.rint(fmap / scale[..., None]), -127, 127).astype(np.int8)
    return codes, scale


def dequantize_int8(codes: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(h, w, L) int8, (h, w) float32 -> (h, w, L) float32."""
    return codes.astype(np.float32) * scales[..., None].astype(np.float32)


def bilinear_cells(uv: np.ndarray, image_hw: tuple[int, int], map_hw: tuple[int, int]):
    """Corner indices and weights for bilinear sampling of a (h, w) map at image pixels uv (K, 2).

    Returns ``(i0, i1, j0, j1, wy, wx)``: rows i0/i1, columns j0/j1 (int arrays of shape (K,)) and the weights
    of i1 / j1 (float32 (K,)); feature = (1-wy)(1-wx) m[i0,j0] + (1-wy) wx m[i0,j1] + wy (1-wx) m[i1,j0] + wy wx m[i1,j1].
    A NaN / inf pixel coordinate is a ValueError.
    """
    H, W = image_hw
    h, w = map_hw
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(uv).all():
        raise ValueError(f"pixel coordinates hold NaN / inf (row {int(np.argmin(np.isfinite(uv).all(1)))})")
    x = np.clip((uv[:, 0] + 0.5) * w / W - 0.5, 0, w - 1)
    y = np.clip((uv[:, 1] + 0.5) * h / H - 0.5, 0, h - 1)
    j0 = np.floor(x).astype(np.int64)
    i0 = np.floor(y).astype(np.int64)
    j1 = np.minimum(j0 + 1, w - 1)
    i1 = np.minimum(i0 + 1, h - 1)
    return i0, i1, j0, j1, (y - i0).astype(np.float32), (x - j0).astype(np.float32)


def sample_map(fmap: np.ndarray, uv: np.ndarray, image_hw: tuple[int, int], normalize: bool = True) -> np.ndarray:
    """Bilinear features (K, L) float32 of a (h, w, L) map at image pixels uv (K, 2); L2-normalised by default."""
    h, w = fmap.shape[:2]
    i0, i1, j0, j1, wy, wx = bilinear_cells(uv, image_hw, (h, w))
    wy, wx = wy[:, None], wx[:, None]
    out = ((1 - wy) * (1 - wx) * fmap[i0, j0] + (1 - wy) * wx * fmap[i0, j1]
           + wy * (1 - wx) * fmap[i1, j0] + wy * wx * fmap[i1, j1]).astype(np.float32)
    if normalize:
        out /= np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    return out


def sample_int8_map(codes: np.ndarray, scales: np.ndarray, uv: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """:func:`sample_map` on an int8 map, dequantising only the 4 corner cells of each pixel."""
    h, w = codes.shape[:2]
    i0, i1, j0, j1, wy, wx = bilinear_cells(uv, image_hw, (h, w))
    wy, wx = wy[:, None], wx[:, None]

    def cell(i, j):
        return codes[i, j].astype(np.float32) * scales[i, j][:, None]

    out = ((1 - wy) * (1 - wx) * cell(i0, j0) + (1 - wy) * wx * cell(i0, j1)
           + wy * (1 - wx) * cell(i1, j0) + wy * wx * cell(i1, j1))
    return (out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)).astype(np.float32)
