"""Reducer quality for L' in {16, 32, 64, 128}: reconstruction on the vocabulary and on image features.

    .venv/bin/python benchmarks/bench_reducer.py [--cache DIR | --workdir DIR --scenes 2 --frames 3 --image-scale 0.25]
        [--dims 16,32,64,128] [--rays 20000]

Fits U on the cache's vocabulary text embeddings (76 prompts; ``langocc.reducer.fit_reducer``: Adam lr 1e-3,
<= 250 epochs, early stop) and reports, per L':
* vocabulary: mean / min cos(t, t^) over the 76 prompts (the training set);
* image features (held out: the reducer never sees them): mean cos(f, f^) of teacher features at ``--rays`` random
  ray pixels of the cache, and the fraction whose argmax over the vocabulary prompts is unchanged when both sides are
  reduced (``argmax_p <f', t'_p>`` vs ``argmax_p <f, t_p>``) -- what zero-shot occupancy depends on;
* fit time (s) and epochs.
The headline per L' is that argmax share: the reduced space against the full L on the same features, in one run.
Without ``--cache`` a synthetic world is generated and extracted with the oracle teacher (L = 384).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch
from world import add_world_args, world_mcap  # benchmarks/world.py, beside this script

from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.reducer import Reducer, fit_reducer


def ray_features(cache: FeatureCache, n: int, seed: int = 0) -> np.ndarray:
    feats = []
    for scene in cache.iter_scenes():
        for kf in scene.keyframes:
            for cam in kf.cameras:
                feats.append(cam.ray_features)
    f = np.concatenate(feats)
    idx = np.random.default_rng(seed).choice(len(f), size=min(n, len(f)), replace=False)
    return f[idx]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default=None)
    add_world_args(ap, scenes=2, frames=3, image_scale=0.25)
    ap.add_argument("--dims", default="16,32,64,128")
    ap.add_argument("--rays", type=int, default=20000)
    args = ap.parse_args()
    cache_dir = args.cache
    if cache_dir is None:
        work = args.workdir or tempfile.mkdtemp(prefix="bench_reducer_")
        mcap = world_mcap(work, args.scenes, args.frames, args.image_scale)
        cache_dir = os.path.join(work, f"cache-oracle-x{args.image_scale}")
        if not os.path.isfile(os.path.join(cache_dir, "manifest.json")):
            run_extraction(ExtractConfig(mcap_dir=mcap, out_dir=cache_dir, teacher="oracle",
                                         teacher_options={"stride": max(1, round(32 * args.image_scale))}))
    cache = FeatureCache(cache_dir)
    te = cache.text_embeddings()
    t = te.embeddings
    f = ray_features(cache, args.rays)
    full_arg = (f @ t.T).argmax(1)
    print(f"cache {cache_dir}: teacher {cache.meta.teacher_id}, L={cache.meta.feature_dim}, {len(t)} prompts, "
          f"{len(f)} image features")
    print("| L' | vocab cos mean | vocab cos min | image cos mean | image argmax kept | fit s | epochs (stop) |")
    print("|---|---|---|---|---|---|---|")
    for dim in (int(d) for d in args.dims.split(",")):
        t0 = time.perf_counter()
        fit = fit_reducer(t, dim)
        secs = time.perf_counter() - t0
        r = Reducer(U=fit.U.numpy(), teacher_id=cache.meta.teacher_id, vocabulary_hash=cache.meta.vocabulary_hash)
        vcos = (r.reconstruct(r.reduce(t)) * t).sum(1)
        icos = (r.reconstruct(r.reduce(f)) * f).sum(1)
        kept = ((r.reduce(f) @ r.reduce(t).T).argmax(1) == full_arg).mean()
        print(f"| {dim} | {vcos.mean():.4f} | {vcos.min():.4f} | {icos.mean():.4f} | {kept:.3f} | {secs:.2f} | "
              f"{len(fit.losses)} ({fit.stop_reason}) |")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
