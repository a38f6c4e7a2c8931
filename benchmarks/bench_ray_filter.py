"""What ``data.ray_filter: grid`` drops and costs: share of LiDAR points kept and draw time, with vs without.

    python benchmarks/bench_ray_filter.py --cache QS/cache [--config cpu] [--scene synth-0001]

Prints the share of the cache's LiDAR points (all cameras of every frame of horizon-H windows centred at keyframes
0, 10, 19 of each scene) that lie inside the grid in ego(t0) and within ``render.far``, and the time of
``draw_rays`` for ``data.rays_per_sample`` rays on 10 keyframes of one scene, both ways side by side in one run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from langocc.config import load_config
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import draw_rays, lidar_rays_kept, window_lidar
from langocc.pipeline.train.stream import temporal_windows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--scene", default=None, help="scene timed (default: the first)")
    args = ap.parse_args()
    cfg = load_config(args.config)
    H, bounds, far = cfg.data.horizon, tuple(cfg.grid.bounds), float(cfg.render.far)
    cache = FeatureCache(args.cache)
    total = kept = 0
    for entry in cache.scenes():
        windows = dict(temporal_windows(cache.load_scene(entry).keyframes, H))
        for t0 in sorted({0, len(windows) // 2, len(windows) - 1}):
            frames = windows[t0]
            for row in window_lidar(frames, frames[H]):
                for cam_lidar in row:
                    total += 0 if cam_lidar is None else len(cam_lidar.distance)
                    kept += len(lidar_rays_kept(cam_lidar, bounds, far))
    print(f"horizon {H}: {kept / max(total, 1):.4f} of {total} LiDAR points kept inside the grid and far={far:g}")
    entry = next(e for e in cache.scenes() if args.scene in (None, e.scene_name))
    windows = dict(temporal_windows(cache.load_scene(entry).keyframes, H))
    centres = list(windows)[::2][:10]
    ms = {}
    for name, lim in (("all points", {}), ("inside grid", {"keep_inside": bounds, "max_distance": far})):
        t = time.perf_counter()
        for t0 in centres:
            draw_rays(windows[t0], windows[t0][H], H, cfg.data.rays_per_sample, "lidar", np.random.default_rng(0), **lim)
        ms[name] = (time.perf_counter() - t) / len(centres) * 1e3
    print(f"draw_rays, {cfg.data.rays_per_sample} rays: all points {ms['all points']:.1f} ms, inside grid "
          f"{ms['inside grid']:.1f} ms per sample (ratio {ms['inside grid'] / ms['all points']:.2f})")


if __name__ == "__main__":
    main()
