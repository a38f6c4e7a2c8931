"""How much better than a constant do checkpoints fit the teacher? Per-ray rendering MSE by frame offset and range.

For the training stream of a cache (the trainer's own plan, windows and ray draws: the rays a run trains on), every
checkpoint renders each sample's rays and the squared error ``|F_r - t_r|^2`` to the (reduced) teacher feature is
split by ``|frame offset|`` and by the LiDAR distance of the ray (every ray counts, also one of zero opacity, which
the training loss skips). Beside them the **best constant**: the one vector
``m = mean_r t_r`` of these very rays rendered for every ray (MSE ``mean_r |t_r - m|^2``, in-sample, so optimistic).
A loss curve alone does not say whether a run has learned anything about the images; this does. Example (numbers in
docs/training.md)::

    python benchmarks/ray_loss_breakdown.py --cache QS/cache --reducer QS/reducer.pt --samples 8 \\
        --checkpoint RUN_A/checkpoint.pt --checkpoint RUN_B/checkpoint.pt

The checkpoints must share the first one's data config (horizon, rays per sample, ray source), which defines the rays.
"""
from __future__ import annotations

import argparse
import itertools
import tempfile
from pathlib import Path

import numpy as np
import torch

from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.train.batch import collate
from langocc.pipeline.train.checkpoint import load_model
from langocc.pipeline.train.source import CacheSource
from langocc.pipeline.train.stream import stream_samples
from langocc.pipeline.train.trainer import Trainer
from langocc.reducer import Reducer
from langocc.rendering import render_outputs

OFFSET_BINS = ((0, 0), (1, 3), (4, 6), (7, 12))
RANGE_BINS = ((0, 10), (10, 20), (20, 40))


def breakdown(err: np.ndarray, offset: np.ndarray, distance: np.ndarray) -> dict:
    """Mean error overall, per |offset| bin and per LiDAR-distance bin (NaN where a bin is empty)."""
    def mean(mask):
        return float(err[mask].mean()) if mask.any() else float("nan")

    out = {"all": float(err.mean())}
    out.update({f"|dt| {a}-{b}": mean((offset >= a) & (offset <= b)) for a, b in OFFSET_BINS})
    out.update({f"{a}-{b} m": mean((distance >= a) & (distance < b)) for a, b in RANGE_BINS})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, type=Path)
    ap.add_argument("--reducer", type=Path, help="the runs' reducer (when they trained on a full-L cache)")
    ap.add_argument("--checkpoint", action="append", required=True, type=Path, help="repeatable")
    ap.add_argument("--samples", type=int, default=8, help="training samples (keyframes) of epoch 0 to render")
    ap.add_argument("--split", default="train")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    cache = FeatureCache(args.cache)
    reduce = Reducer.load(args.reducer).reduce if args.reducer else None
    models = [load_model(c)[:2] for c in args.checkpoint]
    cfg = models[0][1]
    cfg.data.split = args.split
    source = CacheSource(cache, args.split)
    with tempfile.TemporaryDirectory() as tmp:  # the trainer only plans and draws here; it writes nothing
        trainer = Trainer(cfg, source, Path(tmp), reduce=reduce)
        samples = stream_samples(trainer._plan(0), source.iter_keyframes, trainer._build(0), cfg.data.horizon)
        offset, distance, targets, errors = [], [], [], [[] for _ in models]
        gen = torch.Generator()
        with torch.no_grad():
            for s in itertools.islice(samples, args.samples):
                b = collate([s])
                offset.append(np.abs(s.ray_offset.astype(np.int64)))
                distance.append(s.ray_distance)
                targets.append(b.targets[0].numpy())
                for i, (model, c) in enumerate(models):
                    out = model(b.images, b.K, b.T_ego_cam)
                    gen.manual_seed(1)  # the same stratified samples for every checkpoint
                    rr = render_outputs(out, list(b.origins), list(b.directions), c.grid, c.render, training=True,
                                        generator=gen)[0]
                    errors[i].append(((rr.features - b.targets[0]) ** 2).sum(-1).numpy())
    offset, distance, t = np.concatenate(offset), np.concatenate(distance), np.concatenate(targets)
    rows = [("best constant (in-sample mean target)", ((t - t.mean(0)) ** 2).sum(-1))]
    rows += [(str(c), np.concatenate(e)) for c, e in zip(args.checkpoint, errors)]
    print(f"{len(t)} rays of {args.samples} samples ({args.split}); per-ray MSE |F - t|^2")
    header = list(breakdown(rows[0][1], offset, distance))
    print(f"{'':48s} " + " ".join(f"{h:>10s}" for h in header))
    for name, err in rows:
        b = breakdown(err, offset, distance)
        print(f"{name[-48:]:48s} " + " ".join(f"{b[h]:10.3f}" for h in header))


if __name__ == "__main__":
    main()
