"""Time `langocc synth` on the quickstart world (6 scenes x 20 keyframes x 6 cameras, image scale 0.25).

Prints wall seconds, images/s, CPU seconds (this process + its workers) and the ratio to the 120 s target
(ratio <= 1 meets it). The load average is printed too: the figure is only meaningful on an otherwise idle
machine with the stated number of cores.

    .venv/bin/python benchmarks/bench_synth.py [--scenes 6 --frames 20 --image-scale 0.25 --workers 2]
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from langocc.pipeline.synth import SynthConfig, generate_dataroot

TARGET_S = 120.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--image-scale", type=float, default=0.25)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="write the world here instead of a temp folder")
    args = ap.parse_args()
    cfg = SynthConfig(scenes=args.scenes, frames=args.frames, seed=args.seed, image_scale=args.image_scale,
                      workers=args.workers)
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    out = args.keep or tmp / "world"
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    generate_dataroot(cfg, out, progress=False)
    wall = time.perf_counter() - t0
    ru_self, ru_children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = ru_self.ru_utime + ru_self.ru_stime + ru_children.ru_utime + ru_children.ru_stime
    n_images = cfg.scenes * cfg.frames * 6
    size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"world: {cfg.scenes} scenes x {cfg.frames} keyframes x 6 cameras at scale {cfg.image_scale} "
          f"({cfg.image_size[0]}x{cfg.image_size[1]}), workers={cfg.workers}, cpus={os.cpu_count()}, "
          f"load average at start {load0:.1f}")
    print(f"wall {wall:.1f} s | {n_images / wall:.1f} images/s | {cfg.scenes * cfg.frames / wall:.2f} keyframes/s | "
          f"cpu {cpu:.1f} s | {size_mb:.0f} MB written")
    verdict = "meets" if wall <= TARGET_S else "misses"
    print(f"ratio to the {TARGET_S:.0f} s target: {wall / TARGET_S:.2f} ({verdict} it)")


if __name__ == "__main__":
    main()
