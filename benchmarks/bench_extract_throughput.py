"""Extraction throughput versus the bare teacher forward pass on the same batches, side by side.

    .venv/bin/python benchmarks/bench_extract_throughput.py [--workdir DIR] [--scenes 1] [--frames 3]
        [--image-scale 0.5] [--teacher oracle|maskclip|both] [--repeats 2]

*Bare*: every view of the world is decoded and ``teacher.prepare``d first (untimed); then ``teacher.forward`` runs
on the same per-keyframe batches the extraction uses (6 images), timed. *Extraction*: ``run_extraction`` into a
fresh folder; timed is its threaded loop (MCAP read, JPEG decode, resize, JPEG re-encode, ray projection, prepare,
forward, int8 quantisation, Arrow writes with fsync), without the one-off teacher load and text table.
Ratio = extraction images/s over bare images/s = ``t_bare / t_extraction`` (target >= 0.90), median over the
``--repeats``, the two contenders alternating.
The maskclip teacher runs with RANDOM weights (speed does not depend on the weights) at its default input
416 x 736, with a 2-prompt vocabulary (the text table is outside the timed loop anyway).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import cv2
import numpy as np
from world import add_world_args, small_vocabulary, world_mcap  # benchmarks/world.py, beside this script

from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.records import CAMERA_NAMES
from langocc.pipeline.teachers import build_teacher
from langocc.pipeline.teachers.base import TeacherView


def bare_forward_seconds(teacher, mcap: str) -> tuple[float, int]:
    batches = []
    for path in list_scenes(mcap):
        with open_scene(path) as scene:
            teacher.begin_scene(scene.info)
            for kf in scene.keyframes():
                batch = []
                for name in CAMERA_NAMES:
                    c = kf.cameras[name]
                    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(c.jpeg, np.uint8), cv2.IMREAD_COLOR),
                                       cv2.COLOR_BGR2RGB)
                    ids = None if c.instance_png is None else cv2.imdecode(np.frombuffer(c.instance_png, np.uint8),
                                                                           cv2.IMREAD_UNCHANGED)
                    batch.append(teacher.prepare(TeacherView(rgb, f"{kf.scene_name}/{kf.sample_token}/{name}",
                                                             instance_ids=ids)))
                batches.append(batch)
    t0 = time.perf_counter()
    for batch in batches:
        teacher.forward(batch)
    return time.perf_counter() - t0, sum(len(b) for b in batches)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_world_args(ap, scenes=1, frames=3, image_scale=0.5)
    ap.add_argument("--teacher", default="both", choices=["oracle", "maskclip", "both"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cache-size", default="256x704")
    args = ap.parse_args()
    work = args.workdir or tempfile.mkdtemp(prefix="bench_extract_")
    mcap = world_mcap(work, args.scenes, args.frames, args.image_scale)
    vocab = small_vocabulary(work)
    size = tuple(int(v) for v in args.cache_size.split("x"))
    setups = []
    if args.teacher in ("oracle", "both"):
        setups.append(("oracle", {"stride": max(1, round(32 * args.image_scale))}))
    if args.teacher in ("maskclip", "both"):
        setups.append(("maskclip", {}))
    print(f"world: {args.scenes} scene(s) x {args.frames} keyframes x 6 cameras, image scale {args.image_scale}; "
          f"cache images {args.cache_size}; {os.cpu_count()} CPUs; workdir {work}")
    print("| teacher | images | bare forward s | extraction loop s | bare img/s | extraction img/s | "
          "ratio t_bare / t_extraction |")
    print("|---|---|---|---|---|---|---|")
    for name, options in setups:
        teacher = build_teacher(name, **options)
        bare, ext, n = [], [], 0
        for r in range(args.repeats):  # alternate the contenders
            t, n = bare_forward_seconds(teacher, mcap)
            bare.append(t)
            out = os.path.join(work, f"cache-{name}-{time.time_ns()}")
            rep = run_extraction(ExtractConfig(mcap_dir=mcap, out_dir=out, teacher=name, teacher_options=options,
                                               image_size=size, vocabulary=vocab), teacher=teacher)
            assert rep.images == n and rep.manifest
            ext.append(rep.pipeline_seconds)
        tb, te = statistics.median(bare), statistics.median(ext)
        print(f"| {name} | {n} | {tb:.2f} | {te:.2f} | {n / tb:.2f} | {n / te:.2f} | {tb / te:.3f} |")


if __name__ == "__main__":
    main()
