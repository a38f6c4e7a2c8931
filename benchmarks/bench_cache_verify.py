"""Cost of the feature cache's checksums: shard streaming and the streaming trainer, checks on against off.

A reader checks a cache file against the manifest's xxh3_128 (one pass over its bytes) when it first opens it
(``FeatureCache(checksums=True)``, the default; an unchanged file is not hashed again by the same reader). Side by
side in one run, on and off alternating (which goes first alternates too):

1. ``stream``: :class:`~langocc.pipeline.train.source.CacheSource` on a fresh reader streams every scene of the
   split once, each record batch decoded into cameras (no JPEG decode, no feature sampling): the cache part of a
   training epoch alone, with every shard hashed, where the check weighs most. ``--stream-rounds`` pairs;
2. ``train``: ``langocc train``'s trainer on that source for ``--steps`` steps: seconds per step of ``fit()``,
   ``--repeats`` pairs;
3. ``bound``: the hash of the split's shards against the trainer's seconds per epoch: what the check can cost at
   most, once per shard and reader.

Times are the process's CPU seconds (``time.process_time``; one torch thread, samples built in the loop), which
other jobs on the machine move less than wall time. The headline of 1 and 2 is the median over the pairs of
t_off / t_on (= throughput on / off; 1.00: the checks cost nothing). One untimed stream of each kind first puts
the shards in the page cache, and one untimed trainer run comes before the trainer pairs.

Without ``--cache`` it builds a synthetic world and its cache (oracle teacher, the config's input size) in
``--workdir``::

    python benchmarks/bench_cache_verify.py --workdir /tmp/bench_verify
    python benchmarks/bench_cache_verify.py --cache QS/cache --reducer QS/reducer.pt --config cpu
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from world import add_world_args, world_mcap  # benchmarks/world.py, beside this script

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.feature_cache.io import xxh3_file
from langocc.pipeline.train.run import fit_to_cache_and_reducer
from langocc.pipeline.train.source import CacheSource
from langocc.pipeline.train.trainer import Trainer


def build_cache(workdir: str, args, image_size) -> Path:
    """A cache of a synthetic world in ``workdir`` (reused when complete)."""
    mcap = world_mcap(workdir, args.scenes, args.frames, args.image_scale)
    out = Path(workdir) / f"cache-{os.path.basename(os.path.dirname(mcap))}-{image_size[0]}x{image_size[1]}"
    if not (out / "manifest.json").is_file():
        run_extraction(ExtractConfig(mcap_dir=mcap, out_dir=str(out), teacher="oracle", image_size=image_size))
    return out


def stream_seconds(cache_dir: Path, split: str, checksums: bool) -> tuple[float, int]:
    """CPU seconds of streaming every scene of ``split`` once on a fresh reader (cameras decoded), camera rows."""
    source = CacheSource(FeatureCache(cache_dir, checksums=checksums), split)
    t0 = time.process_time()
    for scene in source.lengths():
        for kf in source.iter_keyframes(scene.scene_name):
            assert kf.cameras
    return time.process_time() - t0, source.n_rows_read


def train_seconds_per_step(cfg, cache_dir: Path, reducer, checksums: bool) -> float:
    """CPU seconds per step of the trainer's ``fit()`` streaming the cache (a throwaway run folder)."""
    cache = FeatureCache(cache_dir, checksums=checksums)
    cfg, extra, reduce_fn = fit_to_cache_and_reducer(cfg, cache, reducer)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, CacheSource(cache, cfg.data.split), Path(tmp) / "run", reduce=reduce_fn,
                          extra_state=extra)
        t0 = time.process_time()
        result = trainer.fit()
        return (time.process_time() - t0) / result.steps


def timed(fn) -> float:
    """Wall seconds of ``fn()``."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def paired(measure, rounds: int, label: str) -> tuple[float, float, float]:
    """(median t_on, median t_off, median over the pairs of t_off / t_on); prints every pair."""
    on, off, ratios = [], [], []
    for r in range(rounds):
        t = {c: 0.0 for c in (True, False)}
        for checksums in ((True, False) if r % 2 == 0 else (False, True)):
            t[checksums] = measure(checksums)
        on.append(t[True])
        off.append(t[False])
        ratios.append(t[False] / t[True])
        print(f"{label} pair {r}: on {t[True]:.4f} s, off {t[False]:.4f} s", flush=True)
    return statistics.median(on), statistics.median(off), statistics.median(ratios)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=None, help="an existing cache (default: build one in --workdir)")
    ap.add_argument("--reducer", type=Path, default=None)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--stream-rounds", type=int, default=40, help="on/off pairs of the stream")
    ap.add_argument("--steps", type=int, default=16, help="trainer steps per run (0: no trainer runs)")
    ap.add_argument("--repeats", type=int, default=8, help="on/off pairs of trainer runs")
    ap.add_argument("--threads", type=int, default=1)
    add_world_args(ap, scenes=2, frames=8, image_scale=0.25)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    overrides = (f"train.max_steps={max(args.steps, 1)}", f"train.checkpoint_every={args.steps + 1}",
                 f"train.num_threads={args.threads}", "train.epochs=1000", "data.workers=0")
    cfg = load_config(args.config, parse_overrides(overrides))
    workdir = args.workdir or tempfile.mkdtemp(prefix="bench_cache_verify_")
    cache_dir = args.cache or build_cache(workdir, args, tuple(cfg.model.image_size))
    split = [s for s in FeatureCache(cache_dir).scenes() if s.split == cfg.data.split]
    shards = [cache_dir / s.shard for s in split]
    mb = sum(p.stat().st_size for p in shards) / 1e6
    for checksums in (True, False):  # warm-up: the page cache holds the shards
        _, rows = stream_seconds(cache_dir, cfg.data.split, checksums)
    hash_s = min(timed(lambda: [xxh3_file(p) for p in shards]) for _ in range(10))
    print(f"cache {cache_dir}: split {cfg.data.split!r}: {len(shards)} shards, {mb:.1f} MB, {rows} camera rows, "
          f"{sum(s.n_keyframes for s in split)} keyframes; xxh3_128 of its shards {hash_s * 1e3:.2f} ms "
          f"({mb / 1e3 / hash_s:.1f} GB/s)")
    on, off, ratio = paired(lambda c: stream_seconds(cache_dir, cfg.data.split, c)[0], args.stream_rounds, "stream")
    head = f"({args.threads} torch threads, config {args.config})"
    print(f"stream: median CPU s on {on:.4f}, off {off:.4f}; throughput on / off = {ratio:.3f} over "
          f"{args.stream_rounds} pairs {head}")
    if args.steps < 1:
        return
    train_seconds_per_step(cfg, cache_dir, args.reducer, True)  # warm-up: a process's first fit is the slowest
    on, off, ratio = paired(lambda c: train_seconds_per_step(cfg, cache_dir, args.reducer, c), args.repeats, "train")
    print(f"train: median CPU s/step on {on:.4f}, off {off:.4f}; throughput on / off = {ratio:.3f} over "
          f"{args.repeats} pairs of {args.steps} steps {head}")
    epoch_s = off * sum(s.n_keyframes for s in split) / cfg.train.batch_size
    print(f"bound: hashing the split's shards costs {hash_s * 1e3:.2f} ms = {100 * hash_s / epoch_s:.2f} % of a "
          f"training epoch ({epoch_s:.2f} s), once per shard and reader")


if __name__ == "__main__":
    main()
