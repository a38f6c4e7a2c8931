"""Look at what the trainer's augmentation (``data.augment``) does to one sample, and check that it is consistent.

Builds the trainer's sample of one keyframe twice with the same rays (``build_sample``): without and with the
config's augmentation. The LiDAR end points of the sample's current-frame rays (``origins + directions x
distance``, in the sample's possibly mirrored ego frame) are projected into every camera through that sample's own
``T_ego0_cam`` and ``K`` (``K' = A K`` after IDA). If images, intrinsics, poses and rays agree, each point lands on
the same surface in both pictures; the script prints the median colour difference at the points between the two
samples (beside the same for shuffled points) and writes the PNG::

    python benchmarks/augmentation_preview.py --cache QS/cache --config paper --out /tmp/augment.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import build_sample, ray_limits, sample_image
from langocc.pipeline.train.stream import SampleKey, derive_seed, temporal_windows
from langocc.pipeline.viz.augment import camera_pixels, save_augmentation_preview


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--config", default="paper", help="its data.augment is applied (the paper preset: the anchor's)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scene", default=None, help="scene name (default: the first train scene)")
    ap.add_argument("--index", type=int, default=5, help="keyframe index in the scene")
    ap.add_argument("--rays", type=int, default=60000)
    ap.add_argument("--seed", type=int, default=0, help="the augmentation draw")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    cfg = load_config(args.config, parse_overrides(tuple(args.sets)))
    if not cfg.data.augment.enabled:
        raise SystemExit(f"config {args.config}: data.augment is off; set it (e.g. --set data.augment.ida_flip=true)")
    cache = FeatureCache(args.cache)
    entries = [e for e in cache.scenes() if (e.scene_name == args.scene if args.scene else e.split == "train")]
    if not entries:
        raise SystemExit(f"{args.cache}: no scene {args.scene or 'of split train'}")
    H = cfg.data.horizon
    keyframes = cache.load_scene(entries[0]).keyframes
    windows = dict(temporal_windows(keyframes, H))
    if args.index not in windows:
        raise SystemExit(f"{entries[0].scene_name}: no keyframe {args.index} (0..{len(keyframes) - 1})")
    frames, key = windows[args.index], SampleKey(entries[0].scene_name, args.index)
    common = dict(horizon=H, n_rays=args.rays, source="lidar", image_size=tuple(cfg.model.image_size),
                  **ray_limits(cfg))
    plain = build_sample(key, frames, rng=np.random.default_rng(0), **common)
    aug = build_sample(key, frames, rng=np.random.default_rng(0), augment=cfg.data.augment,
                       augment_rng=np.random.default_rng(derive_seed(args.seed, "augment")), **common)
    now = plain.ray_offset == 0
    ends = {name: (s.origins + s.directions * s.ray_distance[:, None])[now] for name, s in (("plain", plain),
                                                                                               ("aug", aug))}
    hw = plain.images.shape[1:3]
    before, after, diffs, shuffled = [], [], [], []
    rng = np.random.default_rng(1)
    for n in range(len(plain.images)):
        ub, zb, okb = camera_pixels(ends["plain"], plain.K[n], plain.T_ego0_cam[n], hw)
        ua, za, oka = camera_pixels(ends["aug"], aug.K[n], aug.T_ego0_cam[n], hw)
        before.append((ub[okb], zb[okb]))
        after.append((ua[oka], za[oka]))
        # the same rays in both: compare colours where a ray's end point is seen in camera n before and after
        both = okb & oka
        if both.any():
            cb, ca = sample_image(plain.images[n], ub[both]), sample_image(aug.images[n], ua[both])
            diffs.append(255 * np.abs(cb - ca).mean(1))
            shuffled.append(255 * np.abs(cb - ca[rng.permutation(len(ca))]).mean(1))
    d, r = np.concatenate(diffs), np.concatenate(shuffled)
    names = [c.name for c in frames[H].cameras]
    a = cfg.data.augment
    title = (f"{key.scene_name} keyframe {args.index}, {args.config}: IDA resize {list(a.ida_resize)}, rotation "
             f"+-{a.ida_rotate_deg} deg, flip {a.ida_flip}; BEV flip {a.bda_flip}")
    save_augmentation_preview(plain.images, aug.images, before, after, names, args.out, title)
    print(f"{len(d)} current-frame LiDAR points seen in both samples: median colour difference {np.median(d):.1f} "
          f"(shuffled points: {np.median(r):.1f}, of 255)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
