"""Would a parameter-free temporal stereo cue give the LSS depth head depth on this cache? A plane-sweep check.

For LiDAR-projected pixels of every camera of keyframe t (every ``--every``-th keyframe of ``--split``), sweep the
depth bins of the cpu preset (``--bins``: start, stop, step of camera z-depth, m), warp each pixel at each depth into
the same camera of keyframe ``t + --offset`` (poses from the cache, in ego(t)), and score the match by the normalised
cross-correlation of ``--patch`` x ``--patch`` grey patches (zero mean, unit norm):

    d*(p) = argmax_d NCC(I_t[p], I_{t+o}[pi_{t+o}(T_{t+o}^-1 T_t K^-1 [p, 1] d)])

and compare d* with the LiDAR z-depth z: ``delta < 1.25`` = share of pixels with ``max(d*/z, z/d*) < 1.25``. Beside
it, the same share for a depth drawn uniformly from the bins (chance) and for the best single depth per image row
(per camera: a position-only prior fitted on the same pixels, which a network that ignores the images can learn). Prints one table
per camera. Example (the figures in docs/training.md)::

    python benchmarks/stereo_feasibility.py --cache QS/cache --patch 7
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from langocc.geometry import invert_transform, project_points, transform_points
from langocc.pipeline.feature_cache.reader import FeatureCache
from langocc.rendering.rays import camera_to_reference


def ncc_descriptors(image: np.ndarray, patch: int) -> torch.Tensor:
    """(1, P*P, H, W) zero-mean, unit-norm grey patches centred on every pixel (replicate padding)."""
    g = torch.from_numpy(image.astype(np.float32).mean(-1))[None, None] / 255.0
    pad = patch // 2
    cols = F.unfold(F.pad(g, (pad,) * 4, mode="replicate"), patch)
    cols = cols - cols.mean(1, keepdim=True)
    cols = cols / (cols.norm(dim=1, keepdim=True) + 1e-3)
    return cols.view(1, patch * patch, *image.shape[:2])


def _sample(desc: torch.Tensor, uv: np.ndarray, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples of desc (1, C, H, W) at pixel coords uv (..., 2) -> (C, ...)."""
    H, W = hw
    g = np.stack([(uv[..., 0] + 0.5) / W * 2 - 1, (uv[..., 1] + 0.5) / H * 2 - 1], -1)
    flat = torch.from_numpy(g.reshape(1, 1, -1, 2)).float()
    out = F.grid_sample(desc, flat, align_corners=False, padding_mode="zeros")[0, :, 0]
    return out.view(desc.shape[1], *uv.shape[:-1])


def sweep(cam, other, T_ref_cam: np.ndarray, T_ref_other: np.ndarray, depths: np.ndarray, patch: int,
          rng: np.random.Generator, max_pixels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(best depth, LiDAR z, pixel row) for up to ``max_pixels`` LiDAR pixels of ``cam`` whose sweep stays in view."""
    hw = tuple(cam.image_size)
    uv, z = cam.ray_uv.astype(np.float64), cam.ray_depth.astype(np.float64)
    if len(uv) > max_pixels:
        sel = rng.choice(len(uv), size=max_pixels, replace=False)
        uv, z = uv[sel], z[sel]
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam.K).T  # camera z = 1
    X_ref = (rays[None] * depths[:, None, None]) @ T_ref_cam[:3, :3].T + T_ref_cam[:3, 3]  # (D, M, 3)
    uv_other, z_other = project_points(other.K, transform_points(invert_transform(T_ref_other), X_ref.reshape(-1, 3)))
    uv_other = np.where(np.isfinite(uv_other), uv_other, -1.0).reshape(*X_ref.shape[:2], 2)
    in_front = z_other.reshape(X_ref.shape[:2]) > 0.1
    H, W = hw
    in_view = in_front & (uv_other[..., 0] >= 0) & (uv_other[..., 0] < W) & (uv_other[..., 1] >= 0) & (uv_other[..., 1] < H)
    d_cur = _sample(ncc_descriptors(cam.image, patch), uv, hw)  # (C, M)
    d_oth = _sample(ncc_descriptors(other.image, patch), uv_other, hw)  # (C, D, M)
    score = (d_oth * d_cur[:, None]).sum(0).numpy()
    score[~in_view] = -np.inf
    keep = in_view.sum(0) > 3
    return depths[score.argmax(0)][keep], z[keep], uv[keep, 1]


def within(pred: np.ndarray, z: np.ndarray, thr: float = 1.25) -> np.ndarray:
    return np.maximum(pred / z, z / pred) < thr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--offset", type=int, default=-1, help="other keyframe: t + offset (same camera)")
    ap.add_argument("--patch", type=int, default=7)
    ap.add_argument("--bins", type=float, nargs=3, default=(1.5, 41.0, 1.0), help="depth bin centres: start stop step")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--max-pixels", type=int, default=2000)
    args = ap.parse_args()
    depths = np.arange(*args.bins)
    cache = FeatureCache(args.cache)
    rng = np.random.default_rng(0)
    per_cam: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for scene in cache.iter_scenes(args.split):
        kfs = scene.keyframes
        for i in range(0, len(kfs), args.every):
            j = i + args.offset
            if not 0 <= j < len(kfs):
                continue
            kf, ok = kfs[i], kfs[j]
            for cam, other in zip(kf.cameras, ok.cameras):
                T_c = camera_to_reference(kf.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
                T_o = camera_to_reference(kf.T_world_ego_lidar, other.T_world_ego, other.T_ego_cam)
                per_cam.setdefault(cam.name, []).append(sweep(cam, other, T_c, T_o, depths, args.patch, rng,
                                                              args.max_pixels))
    print(f"plane sweep, NCC of {args.patch}x{args.patch} grey patches, keyframe t vs t{args.offset:+d}, "
          f"{len(depths)} depth bins {depths[0]:g}..{depths[-1]:g} m; delta<1.25 against the LiDAR z-depth")
    print(f"{'camera':18s} {'pixels':>8s} {'stereo':>7s} {'chance':>7s} {'row prior':>9s}")
    totals = {"pixels": 0, "stereo": 0.0, "chance": 0.0, "prior": 0.0}
    for name, parts in per_cam.items():
        best = np.concatenate([p[0] for p in parts])
        z = np.concatenate([p[1] for p in parts])
        rows = np.floor(np.concatenate([p[2] for p in parts])).astype(int)
        chance = float(np.mean([within(np.full_like(z, d), z).mean() for d in depths]))
        prior = np.empty_like(z)
        for r in np.unique(rows):  # per camera and image row: the bin within 25 % of the most pixels
            m = rows == r
            hits = [within(np.full(m.sum(), d), z[m]).sum() for d in depths]
            prior[m] = depths[int(np.argmax(hits))]
        fig = {"stereo": float(within(best, z).mean()), "chance": chance, "prior": float(within(prior, z).mean())}
        print(f"{name:18s} {len(z):8d} {fig['stereo']:7.3f} {fig['chance']:7.3f} {fig['prior']:9.3f}")
        totals["pixels"] += len(z)
        for k, v in fig.items():
            totals[k] += v * len(z)
    n = max(totals["pixels"], 1)
    print(f"{'all':18s} {totals['pixels']:8d} {totals['stereo'] / n:7.3f} {totals['chance'] / n:7.3f} "
          f"{totals['prior'] / n:9.3f}")

if __name__ == "__main__":
    main()
