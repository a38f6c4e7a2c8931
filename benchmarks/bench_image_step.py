"""The 2D distillation step with the region-balanced loss: weights computed at every step vs kept per keyframe.

One step of ``benchmarks/image_distill.py`` / ``langocc train --set train.image_only=true``: the encoder's context
maps of six camera images at ``model.image_size``, ``model.image_head``, the region-balanced cosine loss
(``loss.image_distill_balance``, :func:`langocc.losses.image_distill_cosine`) against teacher maps of
``--map-size`` and ``--feature-dim`` channels, backward, an AdamW step. The two arms differ only in the loss's
weights (:func:`langocc.losses.region_balance_weights`):

  computed  each step computes them from the teacher maps (before session 22);
  kept      computed once for the keyframe and passed in (``RegionWeightCache``; the script's and the trainer's
            path without IDA).

Also timed alone: the weights of one keyframe (``weights``) and the plain cell-mean loss step (``balance 0``).
Both arms use the same network and inputs, steps interleaved (computed, kept, plain, weights, computed, ...) after
one warm-up each; the median wall time of each. Images: uniform noise. Maps: ``--regions`` random unit
features painted on random rectangles (each cell one region's feature), as a teacher's segments. Whether
``computed`` and ``kept`` give the same loss (same weights and inputs, before any step) is printed too.

Usage: python benchmarks/bench_image_step.py [--config cpu] [--set model.encoder=voxel_sampling]
                                             [--map-size 28 50] [--feature-dim 128] [--repeats 10]
                                             [--threads 2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.losses import image_distill_cosine, region_balance_weights
from langocc.model import LangOccNet

ARMS = ("computed", "kept", "plain", "weights")


def teacher_like_maps(n: int, L: int, h: int, w: int, regions: int, g: torch.Generator) -> torch.Tensor:
    """[n, L, h, w]: each map a background feature with ``regions`` random rectangles of other unit features."""
    feats = torch.nn.functional.normalize(torch.randn(regions + 1, L, generator=g), dim=1)
    maps = feats[0].view(1, L, 1, 1).repeat(n, 1, h, w)
    for m in range(n):
        for r in range(1, regions + 1):
            y0, x0 = int(torch.randint(h, (1,), generator=g)), int(torch.randint(w, (1,), generator=g))
            dy = int(torch.randint(1, max(2, h // 3), (1,), generator=g))
            dx = int(torch.randint(1, max(2, w // 3), (1,), generator=g))
            maps[m, :, y0:y0 + dy, x0:x0 + dx] = feats[r].view(L, 1, 1)
    return maps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--map-size", type=int, nargs=2, default=(28, 50), metavar=("H", "W"))
    ap.add_argument("--feature-dim", type=int, default=128)
    ap.add_argument("--regions", type=int, default=12)
    ap.add_argument("--balance", type=float, default=0.9)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    over = parse_overrides(tuple(args.sets) + ("model.image_head=true", "loss.image_distill_weight=1.0",
                                               f"model.feature_dim={args.feature_dim}"))
    cfg = load_config(args.config, over)
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    opt = torch.optim.AdamW(list(net.encoder.parameters()) + list(net.image_head.parameters()), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    H, W = cfg.model.image_size
    images = torch.rand(6, 3, H, W, generator=g)
    target = teacher_like_maps(6, args.feature_dim, *args.map_size, args.regions, g)
    kept = region_balance_weights(target, args.balance)

    def step(arm: str) -> float:
        t0 = time.perf_counter()
        if arm == "weights":
            region_balance_weights(target, args.balance)
            return time.perf_counter() - t0
        pred = net.image_head(net.encoder.context_maps(images[None])[0])
        balance = 0.0 if arm == "plain" else args.balance
        loss = image_distill_cosine(pred, target, balance, kept if arm == "kept" else None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t0

    # the same loss from the same weights and inputs (before any optimiser step moves them)
    with torch.no_grad():
        pred = net.image_head(net.encoder.context_maps(images[None])[0])
        same = float(image_distill_cosine(pred, target, args.balance)) == float(
            image_distill_cosine(pred, target, args.balance, kept))
    times: dict[str, list[float]] = {a: [] for a in ARMS}
    for a in ARMS:
        step(a)  # warm-up
    for _ in range(args.repeats):
        for a in ARMS:
            times[a].append(step(a))
    med = {a: statistics.median(t) for a, t in times.items()}
    print(f"2D step, {cfg.model.encoder} encoder, image {H} x {W}, maps {args.map_size[0]} x {args.map_size[1]} x "
          f"{args.feature_dim}, balance {args.balance}, {args.threads} threads, median of {args.repeats}:")
    for a in ARMS:
        print(f"  {a:9s} {1e3 * med[a]:8.1f} ms")
    print(f"  computed / kept: {med['computed'] / med['kept']:.2f}x; the weights are "
          f"{med['weights'] / med['computed']:.0%} of a computed step; kept / plain {med['kept'] / med['plain']:.2f}x")
    print(f"  same loss from kept and computed weights: {same}")
    if args.json:
        args.json.write_text(json.dumps({"median_s": med, "times_s": times, "same_loss": same,
                                         "args": {k: (list(v) if isinstance(v, tuple) else v)
                                                  for k, v in vars(args).items() if k != "json"}}, indent=1))


if __name__ == "__main__":
    main()
