"""Vectorised surface shading: per-material colour x procedural pattern x Lambert sun light, and a sky gradient.

Patterns are functions of the world-space hit point, so a surface looks the same from every camera and every
frame (what stereo and multi-view photometric cues need).
"""
from __future__ import annotations

import numpy as np

from . import objects as obj

SKY_HORIZON = np.array([0.80, 0.85, 0.90], np.float32)
SKY_ZENITH = np.array([0.33, 0.52, 0.82], np.float32)
WINDOW_RGB = np.array([0.20, 0.25, 0.33], np.float32)


_PERIOD = 64
_LATTICE = np.random.default_rng(20240611).random(_PERIOD ** 3, dtype=np.float32)
"""Fixed random lattice values (a 64^3 tile, 1 MB: cache-friendly): value noise repeats every 64 lattice cells."""


def value_noise(p: np.ndarray) -> np.ndarray:
    """Smooth lattice value noise in [0, 1] at points (N, 3): trilinear blend (smoothstep weights) of the fixed
    random values at the 8 surrounding integer lattice points (lattice tiled every 64 cells)."""
    p = np.asarray(p, np.float32)
    i = np.floor(p)
    f = p - i
    w = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    i = i.astype(np.int64)
    m = _PERIOD - 1
    ix = (i[:, 0] & m, (i[:, 0] + 1) & m)
    iy = (i[:, 1] & m, (i[:, 1] + 1) & m)
    iz = (i[:, 2] & m, (i[:, 2] + 1) & m)
    wx = (1 - w[:, 0], w[:, 0])
    wy = (1 - w[:, 1], w[:, 1])
    wz = (1 - w[:, 2], w[:, 2])
    out = np.zeros(len(p), np.float32)
    for a in (0, 1):
        for b in (0, 1):
            base = (ix[a] * _PERIOD + iy[b]) * _PERIOD
            wab = wx[a] * wy[b]
            out += wab * (wz[0] * _LATTICE[base + iz[0]] + wz[1] * _LATTICE[base + iz[1]])
    return out


def sky_colour(directions: np.ndarray) -> np.ndarray:
    """Sky gradient (N, 3) in 0..1 from horizon to zenith by the ray's elevation."""
    t = np.sqrt(np.clip(directions[:, 2], 0.0, 1.0))[:, None]
    return SKY_HORIZON * (1 - t) + SKY_ZENITH * t


def shade_surfaces(points: np.ndarray, normals: np.ndarray, material: np.ndarray, directions: np.ndarray,
                   mat_rgb: np.ndarray, mat_pattern: np.ndarray, sun: np.ndarray,
                   shadow: np.ndarray | None = None) -> np.ndarray:
    """Colour (N, 3) in 0..1 of hit points (N, 3) with unit normals (N, 3) and material ids (N,).

    colour = albedo(material, pattern(point)) * (0.42 + 0.7 max(0, n . sun) (1 - shadow) + 0.08 n_z),
    shadow (N,) bool = the point does not see the sun.
    """
    base = mat_rgb[material].copy()
    pat = mat_pattern[material]
    f = np.ones(len(points), np.float32)
    horiz = np.abs(normals[:, 2]) > 0.7
    tangent = points[:, 0] * -normals[:, 1] + points[:, 1] * normals[:, 0]  # coordinate along a vertical face

    def sel(code):
        return np.nonzero(pat == code)[0]

    k = sel(obj.PATTERN_PLAIN)
    f[k] = 0.92 + 0.16 * value_noise(points[k] * 3.0)
    k = sel(obj.PATTERN_ASPHALT)
    f[k] = (0.72 + 0.4 * value_noise(points[k] * 9.0)) * (0.8 + 0.3 * value_noise(points[k] * 0.6))
    k = sel(obj.PATTERN_PAVING)
    if len(k):
        a = np.where(horiz[k], points[k, 0], tangent[k])
        b = np.where(horiz[k], points[k, 1], points[k, 2] * 2.0)
        line = (np.abs(a / 0.6 - np.round(a / 0.6)) < 0.06) | (np.abs(b / 0.6 - np.round(b / 0.6)) < 0.06)
        f[k] = np.where(line, 0.62, 1.0) * (0.85 + 0.25 * value_noise(points[k] * 5.0))
    k = sel(obj.PATTERN_GRASS)
    if len(k):
        n1, n2 = value_noise(points[k] * 2.5), value_noise(points[k] * 11.0)
        f[k] = 0.6 + 0.35 * n1 + 0.3 * n2
        base[k, 0] += 0.12 * (n1 - 0.5)
    k = sel(obj.PATTERN_FACADE)
    if len(k):
        z, h = points[k, 2], tangent[k]
        a, b = np.mod(z, 3.0) / 3.0, np.mod(h, 2.6) / 2.6
        win = ~horiz[k] & (a > 0.35) & (a < 0.8) & (b > 0.2) & (b < 0.75) & (z > 1.0)
        base[k[win]] = WINDOW_RGB + 0.1 * value_noise(points[k[win]] * 0.5)[:, None]
        f[k] = 0.9 + 0.18 * value_noise(points[k] * 4.0)
    k = sel(obj.PATTERN_FOLIAGE)
    f[k] = 0.45 + 0.9 * value_noise(points[k] * 2.2) * (0.5 + 0.7 * value_noise(points[k] * 8.0))
    k = sel(obj.PATTERN_BARK)
    f[k] = 0.75 + 0.4 * value_noise(points[k] * np.array([3.0, 3.0, 12.0]))
    k = sel(obj.PATTERN_GLASS)
    if len(k):
        fres = (1.0 - np.abs(np.einsum("ij,ij->i", normals[k], directions[k]))) ** 2
        base[k] = base[k] * (1 - fres[:, None]) + SKY_HORIZON * fres[:, None] * 0.8
    k = sel(obj.PATTERN_CONE)
    if len(k):
        band = np.mod(points[k, 2], 0.3) > 0.19
        base[k[band]] = (0.95, 0.95, 0.95)
    k = sel(obj.PATTERN_STRIPES)
    if len(k):
        white = np.mod(np.where(horiz[k], points[k, 0], tangent[k]), 0.6) < 0.3
        base[k[white]] = (0.93, 0.93, 0.93)
    k = sel(obj.PATTERN_METAL)
    f[k] = 0.85 + 0.25 * value_noise(points[k] * 8.0)
    k = sel(obj.PATTERN_MARKING)
    f[k] = 0.9 + 0.1 * value_noise(points[k] * 6.0)

    lambert = np.clip(normals @ sun.astype(np.float32), 0.0, None)
    if shadow is not None:
        lambert = np.where(shadow, np.float32(0.0), lambert)
    light = 0.42 + 0.7 * lambert + 0.08 * normals[:, 2]
    return np.clip(base * (f * light)[:, None], 0.0, 1.0)
