"""Can the 3D path carry image content at all? Train the whole model with its voxel features supervised directly at
the keyframe's own LiDAR points, no rendering: a diagnostic upper reference for the rendering loss, not the method.

Each step takes one train keyframe, its ``--rays`` LiDAR-projected pixels of the keyframe itself (horizon 0: the
cache's ``ray_uv`` / ``ray_features``, as the trainer draws them), the 3D end point ``p = o + d * distance`` of each
in ego(t0), and minimises ``mean_p (1 - cos(f(p), t(p)))`` between the model's trilinear voxel feature ``f(p)`` and
the teacher feature ``t(p)`` of that pixel (reduced with ``--reducer``). The density gets no gradient. Prints the
held-out loss (val split, every 4th keyframe) five times, and writes a LangOcc checkpoint (``--out``) that
``langocc evaluate`` scores (its retrieval; the geometry is the initial one) and
``benchmarks/content_sensitivity.py`` probes. ``--init`` starts from a checkpoint of the same architecture (e.g. the
2D path of ``benchmarks/image_distill.py``)::

    python benchmarks/point_distill.py --cache QS/cache --reducer QS/reducer.pt --config cpu \
        --set model.encoder=voxel_sampling --init /tmp/pre2d.pt --steps 150 --out /tmp/point.pt
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.model import LangOccNet
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import draw_rays, model_input_tensors
from langocc.pipeline.train.run import fit_to_cache_and_reducer
from langocc.pipeline.train.trainer import load_init_weights

from _diagnostic_training import add_model_args, train_and_save  # noqa: E402 (benchmarks/ is on sys.path when run as a script)


def point_batch(kf, cfg, n_rays: int, rng: np.random.Generator, reduce) -> tuple[torch.Tensor, ...]:
    """(images [1, N, 3, H, W], K, T_ego_cam, end points [1, R, 3], targets [R, L]) of one keyframe (horizon 0)."""
    rays = draw_rays([kf], kf, 0, n_rays, "lidar", rng, keep_inside=cfg.grid.bounds)
    ends = rays["origins"] + rays["directions"] * rays["ray_distance"][:, None]
    targets = rays["targets"].astype(np.float32)
    if reduce is not None:
        targets = np.asarray(reduce(targets), dtype=np.float32)
    return (*model_input_tensors(kf, tuple(cfg.model.image_size)), torch.from_numpy(ends).float()[None],
            torch.from_numpy(targets))


def point_loss(net: LangOccNet, batch) -> torch.Tensor:
    """``mean (1 - cos(f(p), t(p)))`` of the voxel features at the end points against their teacher features."""
    images, K, T, ends, targets = batch
    _, feats = net.query(ends, net(images, K, T))
    return (1.0 - F.cosine_similarity(feats[0], targets, dim=1)).mean()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_model_args(ap)
    ap.add_argument("--init", type=Path, default=None, help="start from this checkpoint (same architecture)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, parse_overrides(tuple(args.sets)))
    cache = FeatureCache(args.cache)
    cfg, extra, reduce = fit_to_cache_and_reducer(cfg, cache, args.reducer)
    torch.manual_seed(args.seed)
    net = LangOccNet(cfg)
    if args.init is not None:
        load_init_weights(net, args.init, extra.get("model_feature_space"))
    kfs = {split: [kf for e in cache.scenes() if e.split == split for kf in cache.load_scene(e).keyframes]
           for split in ("train", "val")}
    print(f"{len(kfs['train'])} train / {len(kfs['val'])} val keyframes; {cfg.model.encoder} encoder, "
          f"L = {cfg.model.feature_dim}, {args.rays} rays per keyframe")
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-2)
    rng = np.random.default_rng(args.seed)
    held = [point_batch(kf, cfg, args.rays, np.random.default_rng(i), reduce) for i, kf in enumerate(kfs["val"][::4])]

    def held_out() -> float:
        net.eval()
        with torch.no_grad():
            out = [float(point_loss(net, b)) for b in held]
        net.train()
        return float(np.mean(out)) if out else float("nan")

    net.train()

    def step_loss() -> torch.Tensor:
        kf = kfs["train"][rng.integers(len(kfs["train"]))]
        return point_loss(net, point_batch(kf, cfg, args.rays, rng, reduce))

    train_and_save(net, opt, args.steps, step_loss, held_out, cfg, extra, args.out, grad_clip=cfg.train.grad_clip)


if __name__ == "__main__":
    main()
