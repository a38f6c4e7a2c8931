"""How far the image encoder gets from RGB alone: train only the 2D path (backbone, neck, context head and
``model.image_head``) to predict the teacher's feature maps of the cache's train cameras, by the loss of
``loss.image_distill_weight`` (:func:`langocc.losses.image_distill_cosine`), no rendering and no 3D.

Prints the held-out (val split, every 4th keyframe) distillation loss ``mean (1 - cos)`` at five points of the
schedule, and writes a LangOcc checkpoint (``--out``) whose 3D part keeps its initial weights: it can start a run
(``langocc train --set train.init_from=OUT --set model.image_head=true --set loss.image_distill_weight=1 ...``
with the same ``--set model.*``) and be scored by ``benchmarks/retrieval_ceiling.py --checkpoint OUT`` (its 2D head
projected onto LiDAR = the retrieval of what the encoder has learnt)::

    python benchmarks/image_distill.py --cache QS/cache --reducer QS/reducer.pt --config cpu \
        --set model.encoder=voxel_sampling --steps 1500 --out /tmp/pre2d.pt

``langocc train --set train.image_only=true`` (with ``model.image_head=true`` and ``loss.image_distill_weight``)
trains the same through the trainer (checkpoints, ``--resume``, the config's schedule); this script keeps the
keyframes in memory, draws them with replacement and prints the held-out loss.

``--set data.augment.*`` applies the trainer's image augmentation (IDA, :mod:`langocc.augmentation`) to every
training step's images and teacher maps.

``--set loss.image_distill_balance=KAPPA`` trains with the region-balanced loss (every region of a teacher map
weighs alike, ``balance`` of :func:`~langocc.losses.image_distill_cosine`); the held-out loss it prints stays the
plain cell mean, so runs with and without it compare. Without IDA a keyframe's region weights are computed at its
first draw and kept (:class:`~langocc.pipeline.train.region_weights.RegionWeightCache`, as in the trainer).

``--consensus-horizon H`` trains against consensus maps (``consensus_targets.py``): every cell of a train camera that
a LiDAR return projects to holds the mean teacher feature of the return's voxel over the cameras of keyframes
t-H..t+H, the rest keeps the teacher. The held-out loss stays against the teacher's own maps.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from langocc.augmentation import augment_inputs
from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.losses import image_distill_cosine
from langocc.model import LangOccNet
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import model_inputs, teacher_maps
from langocc.pipeline.train.region_weights import RegionWeightCache
from langocc.pipeline.train.run import fit_to_cache_and_reducer

from _diagnostic_training import add_model_args, train_and_save  # noqa: E402 (benchmarks/ is on sys.path when run as a script)
from consensus_targets import scene_consensus_maps  # noqa: E402


def context_maps(net: LangOccNet, images: torch.Tensor) -> torch.Tensor:
    """The encoder's lifted context maps [N, C, h, w] of one keyframe's images [N, 3, H, W] (no lifting)."""
    return net.encoder.context_maps(images[None])[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_model_args(ap)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-scenes", type=int, default=None,
                    help="train on the first N train scenes of the cache only (how much data the encoder needs)")
    ap.add_argument("--consensus-horizon", type=int, default=None, metavar="H",
                    help="train against consensus maps: every cell a LiDAR return projects to holds the mean teacher "
                         "of its voxel over keyframes t-H..t+H (consensus_targets.py); held-out stays the teacher")
    ap.add_argument("--consensus-voxel", type=float, default=0.5, help="voxel size (m) of the consensus")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    over = parse_overrides(tuple(args.sets) + ("model.image_head=true", "loss.image_distill_weight=1.0"))
    cfg = load_config(args.config, over)
    cache = FeatureCache(args.cache)
    cfg, extra, reduce = fit_to_cache_and_reducer(cfg, cache, args.reducer)
    torch.manual_seed(args.seed)
    net = LangOccNet(cfg)
    data: dict[str, list] = {"train": [], "val": []}
    entries = [e for e in cache.scenes() if e.split in data]
    if args.train_scenes is not None:
        train = [e for e in entries if e.split == "train"][:args.train_scenes]
        entries = [e for e in entries if e.split != "train" or e in train]
    replaced = total = 0
    for entry in tqdm(entries, desc="load scenes", unit="scene"):
        kfs = cache.load_scene(entry).keyframes
        if args.consensus_horizon is not None and entry.split == "train":
            maps, stats = scene_consensus_maps(kfs, args.consensus_horizon, args.consensus_voxel, reduce)
            replaced, total = replaced + stats.cells, total + stats.total
        else:
            maps = [teacher_maps(kf, reduce) for kf in kfs]
        for kf, m in zip(kfs, maps):
            images, K, _ = model_inputs(kf, tuple(cfg.model.image_size))
            data[entry.split].append((images, K, m.astype(np.float32)))
    if args.consensus_horizon is not None:
        print(f"consensus targets (t-{args.consensus_horizon}..t+{args.consensus_horizon}, "
              f"{args.consensus_voxel} m voxels): {replaced / max(total, 1):.1%} of the train cells replaced")
    print(f"{len(data['train'])} train / {len(data['val'])} val keyframes "
          f"({sum(e.split == 'train' for e in entries)} train scenes); {cfg.model.encoder} encoder, "
          f"image {tuple(cfg.model.image_size)}, L = {cfg.model.feature_dim}")
    params = list(net.encoder.parameters()) + list(net.image_head.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.05)

    def tensors(images: np.ndarray, maps: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return (torch.from_numpy(images).permute(0, 3, 1, 2).float().div(255.0),
                torch.from_numpy(np.ascontiguousarray(maps)).permute(0, 3, 1, 2))

    val = [tensors(i, m) for i, _, m in data["val"][::4]]  # converted once, scored five times

    def held_out() -> float:
        net.eval()
        with torch.no_grad():
            out = [float(image_distill_cosine(net.image_head(context_maps(net, im)), t)) for im, t in val]  # unweighted
        net.train()
        return float(np.mean(out))

    rng = np.random.default_rng(args.seed)
    aug, aug_rng = cfg.data.augment, np.random.default_rng([args.seed, 1])
    if aug.ida:
        print(f"IDA: resize {list(aug.ida_resize)}, rotation +-{aug.ida_rotate_deg} deg, flip {aug.ida_flip}")

    kappa = cfg.loss.image_distill_balance
    weights = RegionWeightCache(kappa) if kappa > 0 and not aug.ida else None  # as the trainer: kept per keyframe

    def step_loss() -> torch.Tensor:
        i = int(rng.integers(len(data["train"])))
        images, K, maps = data["train"][i]
        if aug.ida:  # the trainer's IDA (the 2D path sees no 3D, so K is not needed after it)
            images, _, maps = augment_inputs(images, K, aug_rng, resize=aug.ida_resize, rotate_deg=aug.ida_rotate_deg,
                                             flip=aug.ida_flip, maps=maps)
        images, target = tensors(images, maps)
        w = None if weights is None else weights([str(i)], target[None])
        return image_distill_cosine(net.image_head(context_maps(net, images)), target, kappa, w)

    train_and_save(net, opt, args.steps, step_loss, held_out, cfg, extra, args.out, sched=sched)


if __name__ == "__main__":
    main()
