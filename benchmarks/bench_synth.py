"""Time `langocc synth` with its worker processes against one process, side by side on the same world.

Generates the world (default: the quickstart world, 6 scenes x 20 keyframes x 6 cameras at image scale 0.25) with
``--workers W`` and with ``--workers 1``, ``--repeats`` times, the order alternating (parallel first in even
repeats) so a drifting machine load biases neither. The output does not depend on the workers (SynthConfig), so
both write the same bytes. Prints each run's wall seconds, images/s and CPU seconds (this process + its workers),
and the headline: the median speed-up ``t(workers 1) / t(workers W)``. The load average is printed too: on a
machine shared with other jobs the workers compete for the same cores.

    .venv/bin/python benchmarks/bench_synth.py [--scenes 6 --frames 20 --image-scale 0.25 --workers 2 --repeats 1]
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from langocc.pipeline.synth import SynthConfig, generate_dataroot


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children."""
    ru_self, ru_children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru_self.ru_utime + ru_self.ru_stime + ru_children.ru_utime + ru_children.ru_stime


def timed_world(cfg: SynthConfig, out: Path) -> tuple[float, float, float]:
    """(wall s, CPU s, MB written) of generating ``cfg`` into the fresh folder ``out`` (removed afterwards)."""
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    generate_dataroot(cfg, out, progress=False)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    shutil.rmtree(out)
    return wall, cpu, size_mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--image-scale", type=float, default=0.25)
    ap.add_argument("--workers", type=int, default=2, help="worker processes of the parallel contender")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.workers < 2:
        raise SystemExit("--workers must be >= 2 (the other contender is --workers 1)")
    cfgs = {w: SynthConfig(scenes=args.scenes, frames=args.frames, seed=args.seed, image_scale=args.image_scale,
                           workers=w) for w in (args.workers, 1)}
    n_images = args.scenes * args.frames * 6
    cfg = cfgs[1]
    print(f"world: {cfg.scenes} scenes x {cfg.frames} keyframes x 6 cameras at scale {cfg.image_scale} "
          f"({cfg.image_size[0]}x{cfg.image_size[1]}), {os.cpu_count()} CPUs, load average at start "
          f"{os.getloadavg()[0]:.1f}")
    walls: dict[int, list[float]] = {w: [] for w in cfgs}
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        for r in range(args.repeats):
            order = (args.workers, 1) if r % 2 == 0 else (1, args.workers)
            for w in order:
                wall, cpu, size_mb = timed_world(cfgs[w], Path(tmp) / f"world_{r}_{w}")
                walls[w].append(wall)
                print(f"repeat {r}, workers {w}: wall {wall:.1f} s | {n_images / wall:.1f} images/s | "
                      f"{args.scenes * args.frames / wall:.2f} keyframes/s | cpu {cpu:.1f} s | {size_mb:.0f} MB",
                      flush=True)
    serial, parallel = statistics.median(walls[1]), statistics.median(walls[args.workers])
    print(f"speed-up t(workers 1) / t(workers {args.workers}) (median of {args.repeats}): {serial / parallel:.2f}x "
          f"(wall {serial:.1f} s -> {parallel:.1f} s); load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
