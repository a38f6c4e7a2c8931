"""Speed of the carving labels (``loss.lidar_carving_weight`` with ``loss.carving_pixel_stride``): three marches of
the same labels, side by side on the same real training windows, all through
:func:`langocc.pipeline.train.batch.lidar_carving_target`, which must give identical labels:

  dense     every sample of every ray up to the longest range, 4096 rays at a time (the baseline, defined here);
  blocked   :func:`langocc.lidar_carving.carve_free` with ``compiled=False``: tensor ops over ``block`` samples of
            every active ray at a time, from where each ray enters the grid, rays dropped at their return, their
            first occupied voxel or where they leave the grid;
  compiled  ``carve_free`` as the trainer runs it: the same march ray by ray in compiled code
            (:mod:`langocc.carving_march`, numba).

    python benchmarks/bench_carving.py --cache QS/cache --config cpu-lidar-pretrain --samples 6

Prints the seconds per sample of each and the headline: the median ratios dense / blocked and blocked / compiled
(the first compiled call, which may compile the march, is a warm-up outside the timings).
"""
from __future__ import annotations

import argparse
import time
from contextlib import nullcontext
from functools import partial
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
    marches = {"dense": dense_carve_free, "blocked": partial(carving.carve_free, compiled=False), "compiled": None}
    print(f"{entry.scene_name}: grid {tuple(cfg.grid.shape)}, step {opts['step']:.2f} m, {opts['carve_rays']} beams, "
          f"camera rays every {opts['pixel_stride']}nd pixel up to {opts['max_range']:.1f} m, horizon {H}, "
          f"{args.threads} thread(s)")
    first = windows[picks[0]]
    lidar_carving_target(first, first[H], rng=np.random.default_rng(0), **opts)  # warm-up: compiles or loads the march
    ratios = {"dense / blocked": [], "blocked / compiled": []}
    for t in picks:
        frames = windows[t]
        out = {}
        for name, march in marches.items():
            with mock.patch.object(carving, "carve_free", march) if march is not None else nullcontext():
                t0 = time.perf_counter()
                lab = lidar_carving_target(frames, frames[H], rng=np.random.default_rng(t), **opts)
                out[name] = (time.perf_counter() - t0, lab)
        for name in ("blocked", "compiled"):
            if not np.array_equal(out["dense"][1], out[name][1]):
                raise SystemExit(f"keyframe {t}: the {name} march gives other labels than the dense one")
        sec = {k: v[0] for k, v in out.items()}
        ratios["dense / blocked"].append(sec["dense"] / sec["blocked"])
        ratios["blocked / compiled"].append(sec["blocked"] / sec["compiled"])
        print(f"keyframe {t:3d}: " + ", ".join(f"{k} {v:.3f} s" for k, v in sec.items())
              + f" per sample (dense / blocked x{ratios['dense / blocked'][-1]:.2f}, blocked / compiled "
              f"x{ratios['blocked / compiled'][-1]:.2f}), labels identical")
    print("median speed-up: " + ", ".join(f"{k} x{np.median(v):.2f}" for k, v in ratios.items()))


if __name__ == "__main__":
    main()
