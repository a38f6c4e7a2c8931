"""Speed of the carving labels (``loss.lidar_carving_weight`` with ``loss.carving_pixel_stride``): the blocked march
of :mod:`langocc.lidar_carving` (samples from where each ray enters the grid, rays dropped at their return, at
their first occupied voxel or where they leave the grid) against a dense march that visits every sample of every
ray up to the longest range, 4096 rays at a time (the baseline, defined here). Both run
:func:`langocc.pipeline.train.batch.lidar_carving_target` on the same real training windows, side by side, and must
give identical labels.

    python benchmarks/bench_carving.py --cache QS/cache --config cpu --samples 6

Prints the seconds per sample of each and the headline: their median ratio (dense / blocked).
"""
from __future__ import annotations

import argparse
import time
from contextlib import nullcontext
from unittest import mock

import numpy as np
import torch

import langocc.lidar_carving as carving
from langocc.config import load_config
from langocc.lidar_carving import FREE, OCCUPIED
from langocc.model.lifting import frustum_voxel_index
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import carving_options, lidar_carving_target
from langocc.pipeline.train.stream import temporal_windows


def dense_carve_free(flat, o, u, step, s_max, s_limit, grid, *, stop_at_occupied, block=None, chunk=4096):
    """The dense march (the baseline), with :func:`langocc.lidar_carving.carve_free`'s signature: every sample
    ``s_k = k step < s_max`` of every ray, ``chunk`` rays at a time."""
    s = torch.arange(0.0, s_max, step)
    if s_limit is None:
        s_limit = torch.full((len(o),), float(s[-1]))
    for c in range(0, len(o), chunk):
        f, inside = frustum_voxel_index(o[c:c + chunk, None, :] + s[None, :, None] * u[c:c + chunk, None, :], grid)
        inside &= s[None, :] <= s_limit[c:c + chunk, None]
        first = torch.full((len(f),), len(s))
        if stop_at_occupied:
            hit = inside & (flat[f] == OCCUPIED)
            first = torch.where(hit.any(dim=1), hit.to(torch.uint8).argmax(dim=1), first)
        flat[f[inside & (torch.arange(len(s))[None, :] < first[:, None])]] = FREE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--config", default="cpu-lidar-pretrain")
    ap.add_argument("--samples", type=int, default=6, help="windows to time (spread over the first train scene)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    H, opts = cfg.data.horizon, carving_options(cfg)
    cache = FeatureCache(args.cache)
    entry = next(e for e in cache.scenes() if e.split == "train")
    windows = dict(temporal_windows(cache.load_scene(entry).keyframes, H))
    picks = sorted(windows)[::max(1, len(windows) // args.samples)][:args.samples]
    ratios = []
    print(f"{entry.scene_name}: grid {tuple(cfg.grid.shape)}, step {opts['step']:.2f} m, {opts['carve_rays']} beams, "
          f"camera rays every {opts['pixel_stride']}nd pixel up to {opts['max_range']:.1f} m, horizon {H}, "
          f"{args.threads} thread(s)")
    for t in picks:
        frames = windows[t]
        out = {}
        for name in ("dense", "blocked"):
            with mock.patch.object(carving, "carve_free", dense_carve_free) if name == "dense" else nullcontext():
                t0 = time.perf_counter()
                lab = lidar_carving_target(frames, frames[H], rng=np.random.default_rng(t), **opts)
                out[name] = (time.perf_counter() - t0, lab)
        if not np.array_equal(out["dense"][1], out["blocked"][1]):
            raise SystemExit(f"keyframe {t}: the blocked march gives other labels than the dense one")
        r = out["dense"][0] / out["blocked"][0]
        ratios.append(r)
        print(f"keyframe {t:3d}: dense {out['dense'][0]:.3f} s, blocked {out['blocked'][0]:.3f} s per sample (x{r:.2f}), "
              f"labels identical")
    print(f"median speed-up x{np.median(ratios):.2f}")


if __name__ == "__main__":
    main()
