"""Where a checkpoint's geometry is right and wrong: recall / precision / IoU of ``density >= tau`` against Occ3D GT
(within mask_camera) per z layer, per range from the ego and per GT class, the ROC AUC of the density between GT
occupied and free voxels, how much the density depends on the images at all, and (``lss`` encoder) the share of the
model's voxels that any frustum point reaches.

The image-dependence figure feeds the network the images of keyframe A, of keyframe B (another scene) and a grey
image, queries the density of each at the same Occ3D voxel centres and prints ``corr(d_A, d_B)``: a network whose
density is only a function of position (a learned prior) gives ~1.0. Example (numbers in docs/training.md)::

    python benchmarks/geometry_breakdown.py --checkpoint RUN/checkpoint.pt --cache QS/cache --mcap QS/mcap --tau 0.05
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.train.batch import model_inputs
from langocc.pipeline.train.checkpoint import load_model
from langocc.pipeline.train.geometry import OCC3D_BOUNDS, OCC3D_SHAPE, IoUCounts, forward_keyframe, occ3d_voxel_centres
from langocc.vocabulary import OCC3D_CLASS_NAMES

FREE = 17
RANGES = ((0, 10), (10, 20), (20, 30), (30, 40), (40, 60))


def lss_coverage(cfg, kf) -> dict:
    """Share of the model grid's voxels that receive at least one LSS frustum point from the keyframe's cameras, per
    range from the ego (what the ``lss`` encoder can fill at all at the config's feature stride and depth bins)."""
    from langocc.model.langocc_net import resize_inputs
    from langocc.model.lifting import depth_bin_centres, frustum_points, frustum_voxel_index

    images, K, T = model_inputs(kf, tuple(cfg.model.image_size))
    _, Kt = resize_inputs(torch.from_numpy(images).permute(0, 3, 1, 2).float()[None], torch.from_numpy(K)[None].float(),
                          tuple(cfg.model.image_size))
    H, W = cfg.model.image_size
    s = cfg.model.feature_stride
    pts = frustum_points(Kt, torch.from_numpy(T)[None].float(), (H, W), (H // s, W // s),
                         depth_bin_centres(cfg.model.depth_bins))
    vox, valid = frustum_voxel_index(pts, cfg.grid)
    X, Y, Z = cfg.grid.shape
    hit = np.zeros(X * Y * Z, bool)
    hit[vox[valid].numpy()] = True
    hit = hit.reshape(X, Y, Z)
    lo, hi = np.array(cfg.grid.bounds[:3]), np.array(cfg.grid.bounds[3:])
    xs = lo[0] + (np.arange(X) + 0.5) * (hi[0] - lo[0]) / X
    ys = lo[1] + (np.arange(Y) + 0.5) * (hi[1] - lo[1]) / Y
    r = np.hypot(xs[:, None], ys[None, :])
    out = {f"{a}-{b}": float(hit[(r >= a) & (r < b)].mean()) for a, b in RANGES}
    out["all"] = float(hit.mean())
    return out


def _density(model, cfg, kf, centres: torch.Tensor, grey: bool = False) -> np.ndarray:
    with torch.no_grad():
        out = forward_keyframe(model, cfg, kf, grey=grey)
        return model.query(centres[None], out)[0][0].float().numpy().reshape(OCC3D_SHAPE)


def _row(c: IoUCounts) -> dict:
    return {"gt": int(c.tp + c.fn), "pred": int(c.tp + c.fp), "recall": c.recall, "precision": c.precision,
            "iou": c.iou}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--mcap", required=True, help="MCAP dir ingested with --occ3d (ground truth)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--tau", type=float, default=0.1)
    ap.add_argument("--every", type=int, default=2, help="score every n-th keyframe (default 2)")
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()
    model, cfg, _ = load_model(Path(args.checkpoint))
    cache = FeatureCache(args.cache)
    scenes = [e for e in cache.scenes() if e.split == args.split]
    if not scenes:
        raise SystemExit(f"{args.cache}: no scenes in split {args.split!r}")
    mcap_of = {Path(p).stem: p for p in list_scenes(args.mcap)}
    missing = [e.scene_name for e in scenes if e.scene_name not in mcap_of]
    if missing:
        raise SystemExit(f"{args.mcap}: no MCAP for scene {missing[0]}")
    centres = torch.from_numpy(occ3d_voxel_centres())
    nx, ny, nz = OCC3D_SHAPE
    vx = (OCC3D_BOUNDS[3] - OCC3D_BOUNDS[0]) / nx
    xs = OCC3D_BOUNDS[0] + (np.arange(nx) + 0.5) * vx
    radius = np.broadcast_to(np.hypot(xs[:, None], xs[None, :])[..., None], OCC3D_SHAPE)
    z_index = np.broadcast_to(np.arange(nz), OCC3D_SHAPE)
    total, layers = IoUCounts(), [IoUCounts() for _ in range(nz)]
    ranges, classes = [IoUCounts() for _ in RANGES], [IoUCounts() for _ in range(FREE)]
    occ_d, free_d = [], []
    n_keyframes, kf_a, kf_b = 0, None, None
    for i, entry in enumerate(scenes):  # one scene in memory at a time (plus the two image-dependence keyframes)
        kfs = cache.load_scene(entry).keyframes
        with open_scene(mcap_of[entry.scene_name]) as scene:  # this scene's GT only
            gt = {k.sample_token: (k.occ.semantics.copy(), k.occ.mask_camera.astype(bool)) for k in scene.keyframes()}
        if i == 0:
            kf_a = kfs[len(kfs) // 2]
        if i == len(scenes) - 1:
            kf_b = kfs[len(kfs) // 4]  # another scene when the split has more than one
        for kf in kfs[:: args.every]:
            n_keyframes += 1
            sem, m = gt[kf.sample_token]
            d = _density(model, cfg, kf, centres)
            g, p = (sem != FREE) & m, (d >= args.tau) & m
            total.add(p, g)
            for k, c in enumerate(layers):
                c.add(p & (z_index == k), g & (z_index == k))
            for (a, b), c in zip(RANGES, ranges):
                s = (radius >= a) & (radius < b)
                c.add(p & s, g & s)
            for k, c in enumerate(classes):
                c.add(p & (sem == k), g & (sem == k))
            occ_d.append(d[g])
            free_d.append(d[m & ~g])
    from sklearn.metrics import roc_auc_score

    occ, free = np.concatenate(occ_d), np.concatenate(free_d)
    rng = np.random.default_rng(0)
    o, f = rng.choice(occ, min(len(occ), 200_000), replace=False), rng.choice(free, min(len(free), 200_000), replace=False)
    auc = float(roc_auc_score(np.r_[np.ones(len(o)), np.zeros(len(f))], np.r_[o, f]))
    d_a = _density(model, cfg, kf_a, centres).ravel()
    d_b = _density(model, cfg, kf_b, centres).ravel()
    d_g = _density(model, cfg, kf_a, centres, grey=True).ravel()
    dep = {"corr_A_B": float(np.corrcoef(d_a, d_b)[0, 1]), "mean_abs_A_B": float(np.abs(d_a - d_b).mean()),
           "mean_abs_A_grey": float(np.abs(d_a - d_g).mean()), "std_A": float(d_a.std())}
    coverage = lss_coverage(cfg, kf_a) if cfg.model.encoder == "lss" else None
    table = {"checkpoint": args.checkpoint, "split": args.split, "tau": args.tau, "n_keyframes": n_keyframes,
             "all": _row(total), "auc_occupied_vs_free": auc,
             "density_quantiles": {"occupied_p10_p50_p90": np.quantile(occ, [0.1, 0.5, 0.9]).round(4).tolist(),
                                   "free_p50_p90_p99": np.quantile(free, [0.5, 0.9, 0.99]).round(4).tolist()},
             "image_dependence": dep, "lss_voxel_coverage": coverage,
             "z_layer": {str(k): _row(c) for k, c in enumerate(layers) if c.tp + c.fn + c.fp},
             "range_m": {f"{a}-{b}": _row(c) for (a, b), c in zip(RANGES, ranges)},
             "gt_class": {OCC3D_CLASS_NAMES[k]: {"gt": int(c.tp + c.fn), "recall": c.recall} for k, c in enumerate(classes)
                          if c.tp + c.fn}}
    fmt = lambda r: f"gt {r['gt']:8d} pred {r['pred']:8d}  recall {r['recall']:.2f} precision {r['precision']:.2f} IoU {r['iou']:.3f}"
    print(f"{args.split}: {n_keyframes} keyframes, tau {args.tau}:  {fmt(_row(total))}")
    print(f"density AUC (GT occupied vs free) {auc:.3f}; image dependence: corr(d_A, d_B) {dep['corr_A_B']:.4f}, "
          f"mean |d_A - d_B| {dep['mean_abs_A_B']:.4f}, mean |d_A - d_grey| {dep['mean_abs_A_grey']:.4f} (std d_A {dep['std_A']:.4f})")
    if coverage is not None:
        print("lss: share of model voxels with >= 1 frustum point, per range (m): "
              + ", ".join(f"{k} {v:.2f}" for k, v in coverage.items()))
    for name, rows in (("range (m)", table["range_m"]), ("z layer", table["z_layer"])):
        for k, r in rows.items():
            print(f"  {name} {k:>6s}: {fmt(r)}")
    print("  GT-class recall: " + ", ".join(f"{k} {v['recall']:.2f}" for k, v in table["gt_class"].items()))
    if args.out:
        Path(args.out).write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
