"""Training speed with the samples built on background threads (``data.workers``) against built in the loop.

Runs ``langocc train``'s trainer (:func:`langocc.pipeline.train.run.train_from_cache`) on a real cache for
``--steps`` steps once per ``--workers`` value, the values interleaved over ``--repeats`` rounds, and checks that
every run of a round has the same losses (the samples must not change). The figure is the steady-state seconds per
step: the last step's ``time_s`` minus the first's, over the steps between (the first step, which builds the model's
buffers and fills the queue, is left out). Also times building the same samples alone, without the model, with
each ``--workers`` value (the data part of a step, and how far it scales with threads).
``--stage pretrain`` (default) trains with the quickstart pretrain's LiDAR carving (its labels are the heaviest
part of a sample), ``--stage finetune`` without::

    python benchmarks/bench_sample_workers.py --cache QS/cache --reducer QS/reducer.pt --config cpu \
        --steps 24 --workers 0 1 2 --repeats 2 --threads 2

Prints one line per run and the median seconds per step of each ``--workers`` value with its ratio to 0.
"""
from __future__ import annotations

import argparse
import functools
import statistics
import tempfile
import time
from pathlib import Path

import torch

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.quickstart import CARVING_PRETRAIN_SETS
from langocc.pipeline.train.prefetch import built_ahead
from langocc.pipeline.train.run import fit_to_cache_and_reducer, train_from_cache
from langocc.pipeline.train.source import CacheSource
from langocc.pipeline.train.stream import stream_samples
from langocc.pipeline.train.trainer import Trainer


def seconds_per_step(history: list[dict]) -> float:
    """Steady-state seconds per step: ``(time_s[last] - time_s[first]) / (steps between)`` of a log_every=1 run."""
    return (history[-1]["time_s"] - history[0]["time_s"]) / (history[-1]["step"] - history[0]["step"])


def build_seconds(cfg, cache_dir: Path, reducer: Path, n: int, workers: int) -> float:
    """Seconds per sample of building the trainer's first ``n`` samples, without the model, on ``workers`` threads
    (0: in the loop); how far the build itself scales with threads (the GIL)."""
    cache = FeatureCache(cache_dir)
    cfg, extra, reduce_fn = fit_to_cache_and_reducer(cfg, cache, reducer)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, CacheSource(cache, cfg.data.split), Path(tmp), reduce=reduce_fn, extra_state=extra)
        stream = functools.partial(stream_samples, trainer._plan(0), trainer.source.iter_keyframes,
                                   horizon=cfg.data.horizon)
        t0 = time.perf_counter()
        with built_ahead(stream, trainer._build(0), workers=workers, ahead=cfg.data.prefetch) as samples:
            for i, _ in enumerate(samples, start=1):
                if i == n:
                    break
        return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--reducer", type=Path, default=None)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--stage", choices=("pretrain", "finetune"), default="pretrain")
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--prefetch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    stage = CARVING_PRETRAIN_SETS if args.stage == "pretrain" else ()
    base = (*stage, f"train.max_steps={args.steps}", "train.max_minutes=null", "train.log_every=1",
            f"train.checkpoint_every={args.steps + 1}", f"train.num_threads={args.threads}",
            f"data.prefetch={args.prefetch}", *args.sets)
    per_step: dict[int, list[float]] = {w: [] for w in args.workers}
    for r in range(args.repeats):
        losses = {}
        for w in args.workers:
            cfg = load_config(args.config, parse_overrides(base + (f"data.workers={w}",)))
            with tempfile.TemporaryDirectory() as tmp:
                result = train_from_cache(cfg, args.cache, Path(tmp) / "run", reducer_path=args.reducer)
            losses[w] = [round(h["loss"], 6) for h in result.history]
            per_step[w].append(seconds_per_step(result.history))
            print(f"round {r}  workers {w}  {per_step[w][-1]:.3f} s/step  final loss {losses[w][-1]:.5f}", flush=True)
        ref = losses[args.workers[0]]
        if any(v != ref for v in losses.values()):
            raise SystemExit(f"round {r}: the losses differ between workers values: {losses}")
    cfg = load_config(args.config, parse_overrides(base))
    for w in args.workers:
        data_s = build_seconds(cfg, args.cache, args.reducer, args.steps, w)
        print(f"building {args.steps} samples alone, workers {w}: {data_s:.3f} s per sample ({args.stage}; "
              f"{args.threads} torch threads)", flush=True)
    ref = statistics.median(per_step[args.workers[0]])
    for w in args.workers:
        m = statistics.median(per_step[w])
        print(f"workers {w}: median {m:.3f} s/step over {args.repeats} rounds, x{ref / m:.2f} vs workers "
              f"{args.workers[0]}  (losses identical in every round)")


if __name__ == "__main__":
    main()
