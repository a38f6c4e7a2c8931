"""A lifted model read from its voxel volume or at the points: training step and query cost, side by side.

``model.lifted_readout`` (docs/model.md, "Reading a lifted model at points") decides how a ``lifted_image_head``
model's features are read: ``voxels`` interpolates the voxel volume, ``points`` reads the lifted 2D head at each
point's own pixels (the renderer at its samples, evaluate at the LiDAR points and Occ3D centres). Two copies of the
same model (the preset plus ``model.encoder=voxel_sampling``, ``image_head``, ``lifted_image_head``, the same
initial weights, ``train.density_init`` as the trainer applies it) differ only in that setting:

  step    forward from six random images (the nuScenes rig at ``model.image_size``), rendering of ``--rays`` rays
          (as ``bench_render.py``), the preset's loss against random unit targets, backward;
  query   under ``no_grad``: the forward and the features at ``--points`` random points of the grid (a LiDAR sweep
          is ~35k points, the Occ3D mask_camera ~300k centres), as ``langocc evaluate`` queries them.

A third arm, ``points_dense``, is the ``points`` model with its dense voxel feature volume formed in every forward
(``outputs.features`` read after it), as the forward did before session 26 made that volume lazy; the ratio
points / points_dense is what not forming it saves.

All arms in one process, runs interleaved (voxels, points, points_dense, voxels, ...) after one warm-up each,
median wall times, printed with the ratios points / voxels and points / points_dense. A random-weight model's rays
stay translucent longer than a trained one's, so the step's extra samples here are an upper side of training's (the
run's ``n_feature_samples`` is printed).

    python benchmarks/bench_lifted_readout.py [--config cpu] [--rays 4096] [--points 300000] [--repeats 5] \
        [--threads 2] [--set KEY=VALUE ...] [--json out.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_render import camera_rig, make_rays  # noqa: E402

from langocc.cli.train import parse_overrides  # noqa: E402
from langocc.config import load_config  # noqa: E402
from langocc.losses import get_loss, ray_weights_from_opacity  # noqa: E402
from langocc.model import LangOccNet  # noqa: E402
from langocc.rendering import render_outputs  # noqa: E402

READOUTS = ("voxels", "points")
ARMS = (*READOUTS, "points_dense")  # the last: points, the dense volume formed in the forward
LIFTED = ("model.encoder=voxel_sampling", "model.image_head=true", "model.lifted_image_head=true")


def _config(args, readout: str):
    cfg = load_config(args.config, parse_overrides((*LIFTED, *args.set, f"model.lifted_readout={readout}")))
    if args.feature_dim:
        cfg.model.feature_dim = args.feature_dim
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--feature-dim", type=int, default=128, help="L (128: the reduced runs of docs/training.md)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    cfgs = {r: _config(args, r) for r in READOUTS}
    cfg = cfgs["voxels"]
    torch.manual_seed(0)
    base = LangOccNet(cfg)
    if cfg.train.density_init is not None:
        from langocc.pipeline.train.trainer import init_density_bias

        init_density_bias(base, cfg.train.density_init)
    state = copy.deepcopy(base.state_dict())
    nets = {}
    for r in ARMS:
        nets[r] = LangOccNet(cfgs[r.split("_")[0]])
        nets[r].load_state_dict(state)
    H, W = cfg.model.image_size
    Ks, Ts = camera_rig((H, W))
    g = torch.Generator().manual_seed(2)
    images = torch.rand(1, len(Ks), 3, H, W, generator=g)
    K, T = torch.tensor(Ks, dtype=torch.float32)[None], torch.tensor(Ts, dtype=torch.float32)[None]
    origins, dirs = make_rays(cfg, args.rays)
    target = torch.nn.functional.normalize(torch.randn(args.rays, cfg.model.feature_dim, generator=g), dim=-1)
    lo, hi = torch.tensor(cfg.grid.bounds[:3]), torch.tensor(cfg.grid.bounds[3:])
    points = (lo + torch.rand(1, args.points, 3, generator=g) * (hi - lo)).float()
    loss_fn = get_loss(cfg.loss.name)
    samples = {}

    def step(r):
        net = nets[r].train()
        net.zero_grad(set_to_none=True)
        out = net(images, K, T)
        if r == "points_dense":
            out.features  # noqa: B018 (forms the dense volume and its graph, as the eager forward did)
        res = render_outputs(out, [origins], [dirs], cfg.grid, cfg.render, training=True,
                             generator=torch.Generator().manual_seed(1))[0]
        (loss_fn(res.features, target, ray_weights_from_opacity(res.opacity)) * cfg.loss.weight).backward()
        samples[r] = res.n_feature_samples

    @torch.no_grad()
    def query(r):
        net = nets[r].eval()
        out = net(images, K, T)
        if r == "points_dense":
            out.features  # noqa: B018
        for i in range(0, points.shape[1], 65536):
            net.query(points[:, i:i + 65536], out)

    results = {}
    for name, fn in (("step", step), ("query", query)):
        times = {r: [] for r in ARMS}
        for r in ARMS:  # warm-up
            fn(r)
        for _ in range(args.repeats):
            for r in ARMS:
                t0 = time.perf_counter()
                fn(r)
                times[r].append(time.perf_counter() - t0)
        med = {r: statistics.median(t) for r, t in times.items()}
        results[name] = {"median_s": med, "times": times, "ratio_points_over_voxels": med["points"] / med["voxels"],
                         "ratio_points_over_points_dense": med["points"] / med["points_dense"]}
        print(f"{name:6s} voxels {med['voxels'] * 1000:8.1f} ms   points {med['points'] * 1000:8.1f} ms   "
              f"points_dense {med['points_dense'] * 1000:8.1f} ms   "
              f"points / voxels {med['points'] / med['voxels']:.2f}x   "
              f"points / points_dense {med['points'] / med['points_dense']:.2f}x")
    print(f"feature samples per step: voxels {samples['voxels']}, points {samples['points']} "
          f"({args.rays} rays, {cfg.render.n_samples} samples each; {args.points} query points, "
          f"{args.threads} threads)")
    results.update(n_feature_samples=samples, rays=args.rays, points=args.points, threads=args.threads,
                   config=args.config, set=args.set)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
