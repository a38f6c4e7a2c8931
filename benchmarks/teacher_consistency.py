"""How view-consistent is the cached teacher? The ceiling of what temporal rendering can ask of a 3D feature volume.

For every ``--every``-th keyframe t of ``--split``, the trainer's own rays (:func:`langocc.pipeline.train.batch.draw_rays`,
horizon ``--horizon``, LiDAR-projected pixels inside the grid) are followed to their LiDAR distance, giving a 3D
point P (ego(t)) and the teacher feature g_r the ray is trained towards (drawn in frame t + dt). P is projected into
the cameras of keyframe t, and the teacher of keyframe t is read there (mean over the cameras that see P):

    c_r = cos(g_r, normalize(mean_n teacher_t,n(pi_n(P))))       against the best constant  cos(g_r, normalize(mean_r g_r))

P counts as *occluded at t* when a LiDAR pixel of keyframe t lies within 1.5 px of its projection with a depth
more than 10 % + 0.3 m shorter. Printed per |dt| range: the share of rays whose point keyframe t sees and has a LiDAR
pixel near, the occluded share, and the mean cosine for visible and occluded points, beside the constant. A feature
volume rendered along the rays of other frames cannot fit the teacher better than these cosines allow (the
view-dependence of the teacher: its stride, bleed, noise; moving objects), whatever the geometry. With
``--reducer`` the comparison is in the reduced space the trainer uses. Example (the figures in docs/training.md)::

    python benchmarks/teacher_consistency.py --cache QS/cache --reducer QS/reducer.pt
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from langocc.config import load_config
from langocc.geometry import invert_transform, project_points, transform_points
from langocc.pipeline.feature_cache.reader import FeatureCache
from langocc.pipeline.train.batch import draw_rays, ray_limits
from langocc.reducer import Reducer
from langocc.rendering.rays import camera_to_reference

RANGES = ((0, 0), (1, 3), (4, 6), (7, 12))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


def teacher_at_points(center, points: np.ndarray, reduce) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (M, L) mean over the centre keyframe's cameras that see each point, seen (M,), occluded (M,))."""
    acc, seen = None, np.zeros(len(points), bool)
    occluded, known = np.zeros(len(points), bool), np.zeros(len(points), bool)
    for cam in center.cameras:
        T = camera_to_reference(center.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
        uv, z = project_points(cam.K, transform_points(invert_transform(T), points))
        H, W = cam.image_size
        ok = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        if not ok.any():
            continue
        f = reduce(np.asarray(cam.features_at(uv[ok].astype(np.float32)), np.float32))
        if acc is None:
            acc = np.zeros((len(points), f.shape[1]), np.float32)
        acc[ok] += f
        seen |= ok
        if len(cam.ray_uv):
            d, j = cKDTree(cam.ray_uv).query(uv[ok], distance_upper_bound=1.5)
            hit = np.isfinite(d)
            idx = np.nonzero(ok)[0][hit]
            known[idx] = True
            occluded[idx] |= z[idx] > np.asarray(cam.ray_depth)[j[hit]] * 1.1 + 0.3
    if acc is None:
        raise SystemExit("no ray point is seen by the centre keyframe's cameras")
    return _unit(acc), seen & known, occluded


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--reducer", default=None, help="compare in the reduced space (as the trainer does)")
    ap.add_argument("--config", default="cpu", help="preset or YAML: grid, far plane and ray filter of the rays")
    ap.add_argument("--split", default="val")
    ap.add_argument("--horizon", type=int, default=12)
    ap.add_argument("--rays", type=int, default=8192, help="rays per keyframe")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = load_config(args.config, {})
    cache = FeatureCache(args.cache)
    red = Reducer.load(args.reducer) if args.reducer else None
    reduce = (lambda x: _unit(np.asarray(red.reduce(x), np.float32))) if red else _unit
    rng = np.random.default_rng(args.seed)
    cols = {k: [] for k in ("offset", "cos", "cos_const", "known", "occluded")}
    n_kf = 0
    for scene in cache.iter_scenes(args.split):
        kfs = scene.keyframes
        for t in range(0, len(kfs), args.every):
            frames = [kfs[min(max(t + o, 0), len(kfs) - 1)] for o in range(-args.horizon, args.horizon + 1)]
            rays = draw_rays(frames, kfs[t], args.horizon, args.rays, "lidar", rng, **ray_limits(cfg))
            points = rays["origins"].astype(np.float64) + rays["directions"] * rays["ray_distance"][:, None]
            target = reduce(rays["targets"].astype(np.float32))
            feat, known, occluded = teacher_at_points(kfs[t], points, reduce)
            const = _unit(target.mean(0, keepdims=True))
            cols["offset"].append(np.abs(rays["ray_offset"]))
            cols["cos"].append((feat * target).sum(-1))
            cols["cos_const"].append((target @ const.T)[:, 0])
            cols["known"].append(known)
            cols["occluded"].append(occluded)
            n_kf += 1
    c = {k: np.concatenate(v) for k, v in cols.items()}
    print(f"{n_kf} keyframes of {args.split}, {len(c['cos'])} rays (horizon {args.horizon}); cosine of the ray's "
          f"teacher feature with keyframe t's teacher at the same 3D point")
    print(f"{'|dt|':>6s} {'rays':>7s} {'checked':>8s} {'occluded':>9s} {'visible':>8s} {'occl.':>7s} {'constant':>9s}")
    for lo, hi in RANGES:
        s = (c["offset"] >= lo) & (c["offset"] <= hi)
        k = s & c["known"]
        vis, occ = k & ~c["occluded"], k & c["occluded"]
        mean = lambda m: float(c["cos"][m].mean()) if m.any() else float("nan")  # noqa: E731
        print(f"{lo:>2d}-{hi:<3d} {s.sum():7d} {k.sum() / max(s.sum(), 1):8.3f} {occ.sum() / max(k.sum(), 1):9.3f} "
              f"{mean(vis):8.3f} {mean(occ):7.3f} {c['cos_const'][s].mean():9.3f}")


if __name__ == "__main__":
    main()
