"""How good are the LiDAR space-carving labels (``loss.lidar_carving_weight``) against the Occ3D GT?

For every ``--every``-th keyframe of ``--split`` (labels built by the trainer's own
:func:`langocc.pipeline.train.batch.lidar_carving_target`, from the cache's LiDAR pixels only):

1. **accumulated returns** at the Occ3D resolution (200 x 200 x 16): the voxels holding a LiDAR return of the
   window t-H..t+H, for each ``--horizon``, against the GT occupancy inside ``mask_camera`` (IoU, precision, recall);
2. **the training labels** on the ``--config`` grid (beams only, then beams + camera rays at ``--pixel-stride``):
   the share of camera-seen cells (any ``mask_camera`` voxel in the cell) labelled occupied / free / unknown, the GT
   volume share at occupied and at free cells (:func:`oracle_geometry.gt_density_volume`), and seconds per sample.

    python benchmarks/carving_labels.py --cache QS/cache --mcap QS/mcap --config cpu
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_geometry import gt_density_volume  # noqa: E402

from langocc.config import GridConfig, load_config  # noqa: E402
from langocc.pipeline.feature_cache import FeatureCache  # noqa: E402
from langocc.pipeline.train.batch import lidar_carving_target  # noqa: E402
from langocc.pipeline.train.geometry import OCC3D_BOUNDS, OCC3D_SHAPE, _gt_by_token  # noqa: E402
from langocc.pipeline.train.stream import temporal_windows  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--mcap", required=True)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--split", default="val")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--horizon", type=int, action="append", help="repeatable; default 0, 4, 12")
    ap.add_argument("--pixel-stride", type=int, default=2)
    args = ap.parse_args()
    cfg = load_config(args.config)
    g, H = cfg.grid, cfg.data.horizon
    occ3d = GridConfig(tuple(OCC3D_BOUNDS), tuple(OCC3D_SHAPE))
    cache = FeatureCache(args.cache)
    scenes = [e for e in cache.scenes() if e.split == args.split]
    gts = _gt_by_token(Path(args.mcap), [e.scene_name for e in scenes])
    common = {"step": min(g.voxel_size), "margin": min(g.voxel_size), "carve_rays": cfg.loss.carving_rays,
              "max_range": 0.5 * float(np.linalg.norm(np.subtract(g.bounds[3:], g.bounds[:3]))) + 5.0}
    acc = {h: np.zeros(3) for h in (args.horizon or [0, 4, 12])}  # tp, fp, fn
    lab = {s: {"n": 0, "seen": 0, "occ": 0, "free": 0, "gt_occ": 0.0, "gt_free": 0.0, "s": 0.0}
           for s in (0, args.pixel_stride)}
    n = 0
    for e in scenes:
        kfs = cache.load_scene(e).keyframes
        for h in acc:
            for t, frames in temporal_windows(kfs, h):
                if t % args.every:
                    continue
                occ = lidar_carving_target(frames, frames[h], occ3d, step=0.4, margin=0.4, carve_rays=1,
                                           rng=np.random.default_rng(0)) == 1
                gocc, mask = gts[frames[h].sample_token]
                acc[h] += [(occ & gocc & mask).sum(), (occ & ~gocc & mask).sum(), (~occ & gocc & mask).sum()]
        for t, frames in temporal_windows(kfs, H):
            if t % args.every:
                continue
            gocc, mask = gts[frames[H].sample_token]
            share = gt_density_volume(gocc, g)
            seen = gt_density_volume(mask, g, solid_below=False) > 0
            for stride, d in lab.items():
                t0 = time.perf_counter()
                y = lidar_carving_target(frames, frames[H], g, rng=np.random.default_rng(t), pixel_stride=stride,
                                         **common)
                d["s"] += time.perf_counter() - t0
                d["n"] += 1
                d["seen"] += seen.sum()
                d["occ"] += (seen & (y == 1)).sum()
                d["free"] += (seen & (y == 0)).sum()
                d["gt_occ"] += share[y == 1].sum() / max((y == 1).sum(), 1)
                d["gt_free"] += share[y == 0].sum() / max((y == 0).sum(), 1)
            n += 1
    print(f"{args.split}: {n} keyframes (every {args.every}th); accumulated LiDAR returns vs Occ3D GT in mask_camera:")
    for h, (tp, fp, fn) in acc.items():
        print(f"  H={h:<3d} IoU {tp / (tp + fp + fn):.3f}  precision {tp / (tp + fp):.3f}  recall {tp / (tp + fn):.3f}")
    print(f"training labels on the {args.config} grid {tuple(g.shape)}, H={H}, {cfg.loss.carving_rays} beams:")
    for stride, d in lab.items():
        name = "beams only" if stride == 0 else f"+ camera rays, stride {stride}"
        print(f"  {name:28s} camera-seen cells: occupied {d['occ'] / d['seen']:.2f} free {d['free'] / d['seen']:.2f} "
              f"unknown {1 - (d['occ'] + d['free']) / d['seen']:.2f}; GT share at occupied {d['gt_occ'] / d['n']:.2f}, "
              f"at free {d['gt_free'] / d['n']:.3f}; {d['s'] / d['n']:.2f} s per sample")


if __name__ == "__main__":
    main()
