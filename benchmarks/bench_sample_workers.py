"""Training speed with the samples built in worker processes (``data.workers``) against built in the loop.

Runs ``langocc train``'s trainer (:func:`langocc.pipeline.train.run.train_from_cache`) on a real cache for
``--steps`` steps once per ``--workers`` value, the values interleaved over ``--repeats`` rounds. First it builds
the same ``--steps`` samples alone, without the model, with each ``--workers`` value: the data part of a step, how
far it scales with workers, and a check that the samples are identical (sha1 of every array). With ``--threads 1``
the runs' losses must be identical too (several torch threads do not sum in a fixed order, so there the largest
difference is printed). The figure is the steady-state seconds per step: the last step's ``time_s`` minus the
first's, over the steps between (the first step, which builds the model's buffers and fills the queue, is left
out). ``--stage pretrain`` (default) trains with the quickstart pretrain's LiDAR carving (its labels are the heaviest
part of a sample), ``--stage finetune`` without::

    python benchmarks/bench_sample_workers.py --cache QS/cache --reducer QS/reducer.pt --config cpu \
        --steps 24 --workers 0 1 2 --repeats 2 --threads 2

Prints one line per run and the median seconds per step of each ``--workers`` value with its ratio to 0.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import statistics
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.quickstart import PRETRAIN_CONFIG
from langocc.pipeline.train.prefetch import planned_samples
from langocc.pipeline.train.run import fit_to_cache_and_reducer, train_from_cache
from langocc.pipeline.train.source import CacheSource
from langocc.pipeline.train.trainer import Trainer


def seconds_per_step(history: list[dict]) -> float:
    """Steady-state seconds per step: ``(time_s[last] - time_s[first]) / (steps between)`` of a log_every=1 run."""
    return (history[-1]["time_s"] - history[0]["time_s"]) / (history[-1]["step"] - history[0]["step"])


def sample_digest(sample) -> str:
    """sha1 of the sample's token and every array it holds (a TrainSample dataclass)."""
    h = hashlib.sha1(sample.sample_token.encode())
    for field in dataclasses.fields(sample):
        value = getattr(sample, field.name)
        if isinstance(value, np.ndarray):
            h.update(field.name.encode())
            h.update(np.ascontiguousarray(value).tobytes())
    return h.hexdigest()


@contextmanager
def plan_trainer(cfg, cache_dir: Path, reducer: Path):
    """The trainer ``langocc train`` would build on this cache (a throwaway run folder): its epoch plan, cache
    source and sample builder."""
    cache = FeatureCache(cache_dir)
    cfg, extra, reduce_fn = fit_to_cache_and_reducer(cfg, cache, reducer)
    with tempfile.TemporaryDirectory() as tmp:
        yield Trainer(cfg, CacheSource(cache, cfg.data.split), Path(tmp), reduce=reduce_fn, extra_state=extra)


def build_alone(cfg, cache_dir: Path, reducer: Path, n: int, workers: int) -> tuple[float, list[str]]:
    """Seconds per sample of building the trainer's first ``n`` samples without the model in ``workers`` processes
    (0: in the loop; how far the build itself scales with workers), and the samples' digests."""
    digests = []
    with plan_trainer(cfg, cache_dir, reducer) as trainer:
        t0 = time.perf_counter()
        data = trainer.cfg.data
        with planned_samples(trainer.epoch_plan(0), trainer.source.iter_keyframes, trainer.sample_builder(0),
                             data.horizon, workers=workers, prefetch=data.prefetch) as samples:
            for sample in samples:
                digests.append(sample_digest(sample))
                if len(digests) == n:
                    break
        return (time.perf_counter() - t0) / n, digests


def read_alone(cfg, cache_dir: Path, reducer: Path, n: int, workers: int) -> tuple[float, int]:
    """Seconds of reading the cache for the first ``n`` planned samples as ``workers`` workers do (each streams the
    scenes of its own share; 0 = the loop's single stream), all workers one after the other in this process, and the
    camera rows read."""
    from langocc.pipeline.train.prefetch import worker_share
    from langocc.pipeline.train.stream import stream_samples

    with plan_trainer(cfg, cache_dir, reducer) as trainer:
        plan = trainer.epoch_plan(0)
        plan = dataclasses.replace(plan, samples=plan.samples[:n])
        shares = [plan] if workers == 0 else [worker_share(plan, 0, w, workers) for w in range(workers)]
        t0 = time.perf_counter()
        for share in shares:
            for _ in stream_samples(share, trainer.source.iter_keyframes, lambda key, frames: None,
                                    trainer.cfg.data.horizon):
                pass
        return time.perf_counter() - t0, trainer.source.n_rows_read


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
    ap.add_argument("--repeats", type=int, default=2, help="training rounds (0: only build and read alone)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    config = PRETRAIN_CONFIG.get(args.config, args.config) if args.stage == "pretrain" else args.config
    base = (f"train.max_steps={args.steps}", "train.log_every=1",
            f"train.checkpoint_every={args.steps + 1}", f"train.num_threads={args.threads}",
            f"data.prefetch={args.prefetch}", *args.sets)
    cfg = load_config(config, parse_overrides(base))
    digests = {}
    for w in args.workers:
        data_s, digests[w] = build_alone(cfg, args.cache, args.reducer, args.steps, w)
        print(f"building {args.steps} samples alone, workers {w}: {data_s:.3f} s per sample ({args.stage}; "
              f"{args.threads} torch threads)", flush=True)
    if any(d != digests[args.workers[0]] for d in digests.values()):
        raise SystemExit("the samples differ between workers values")
    for w in args.workers:
        read_s, rows = read_alone(cfg, args.cache, args.reducer, args.steps, w)
        print(f"reading the cache alone for {args.steps} samples, workers {w}: {read_s:.3f} s in all workers "
              f"({read_s / args.steps:.4f} s per sample), {rows} camera rows", flush=True)
    per_step: dict[int, list[float]] = {w: [] for w in args.workers}
    for r in range(args.repeats):
        losses = {}
        for w in args.workers:
            cfg = load_config(config, parse_overrides(base + (f"data.workers={w}",)))
            with tempfile.TemporaryDirectory() as tmp:
                result = train_from_cache(cfg, args.cache, Path(tmp) / "run", reducer_path=args.reducer)
            losses[w] = np.array([h["loss"] for h in result.history])
            per_step[w].append(seconds_per_step(result.history))
            print(f"round {r}  workers {w}  {per_step[w][-1]:.3f} s/step  final loss {losses[w][-1]:.5f}", flush=True)
        ref = losses[args.workers[0]]
        diff = max(float(np.max(np.abs(v - ref) / np.abs(ref))) for v in losses.values())
        if args.threads == 1 and diff > 0:
            raise SystemExit(f"round {r}: the losses differ between workers values at one thread: {losses}")
        print(f"round {r}: largest relative loss difference to workers {args.workers[0]}: {diff:.1e}"
              + (" (several torch threads do not add up in a fixed order)" if args.threads > 1 else ""))
    print(f"the {args.steps} samples of every workers value are identical (sha1 of every array they hold)")
    if args.repeats < 1:
        return
    ref = statistics.median(per_step[args.workers[0]])
    for w in args.workers:
        m = statistics.median(per_step[w])
        print(f"workers {w}: median {m:.3f} s/step over {args.repeats} rounds, x{ref / m:.2f} vs workers "
              f"{args.workers[0]}")


if __name__ == "__main__":
    main()
