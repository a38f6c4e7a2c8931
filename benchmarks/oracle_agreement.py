"""How often the oracle teacher's pixels point at their own object / Occ3D class (docs/features.md numbers).

    .venv/bin/python benchmarks/oracle_agreement.py [--workdir DIR] [--scenes 2] [--frames 4] [--image-scale 0.1]
        [--stride 8] [--confusion 0,0.1]

On a synthetic world (default: the test suite's tiny world, 160 x 90 images), every non-sky pixel: description
accuracy (most similar of the scene's distinct descriptions is the pixel's own) and class accuracy (most similar
vocabulary prompt is of the pixel's Occ3D class); see :mod:`langocc.pipeline.teachers.oracle_check`.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _features_world import add_world_args, world_mcap  # noqa: E402

from langocc.pipeline.mcap_reader import list_scenes  # noqa: E402
from langocc.pipeline.teachers.oracle import OracleConfig, OracleTeacher  # noqa: E402
from langocc.pipeline.teachers.oracle_check import oracle_agreement  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_world_args(ap, scenes=2, frames=4, image_scale=0.1)
    ap.add_argument("--stride", type=int, default=8)
    ap.add_argument("--confusion", default="0,0.1")
    args = ap.parse_args()
    work = args.workdir or tempfile.mkdtemp(prefix="oracle_agreement_")
    paths = list_scenes(world_mcap(work, args.scenes, args.frames, args.image_scale))
    teacher = OracleTeacher(OracleConfig(stride=args.stride))
    print(f"world {args.scenes} x {args.frames} keyframes, image scale {args.image_scale}, oracle stride {args.stride}")
    print("| confusion rate | pixels | description accuracy | Occ3D class accuracy (vocabulary argmax) |")
    print("|---|---|---|---|")
    for rate in (float(v) for v in args.confusion.split(",")):
        teacher.config = dataclasses.replace(teacher.config, confusion_rate=rate)
        a = oracle_agreement(teacher, paths)
        print(f"| {rate} | {a.pixels} | {a.description_accuracy:.3f} | {a.class_accuracy:.3f} |")


if __name__ == "__main__":
    main()
