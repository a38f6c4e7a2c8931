"""Measure how well a synthetic world's instance images agree with its LiDAR points and GT voxels.

    .venv/bin/python benchmarks/synth_agreement.py DATAROOT [--version v1.0-synth]

Reads only the dataroot's tables and files (see langocc.pipeline.synth.checks.instance_agreement).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from langocc.pipeline.synth.checks import instance_agreement


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataroot", type=Path)
    ap.add_argument("--version", default="v1.0-synth")
    args = ap.parse_args()
    a = instance_agreement(args.dataroot, args.version)
    print(f"LiDAR points whose pixel shows their instance: {100 * a['lidar_points']:.1f} % "
          f"of {a['n_point_projections']} point projections")
    print(f"camera-observed occupied GT voxels whose pixel shows their class: {100 * a['gt_voxels']:.1f} % "
          f"of {a['n_voxel_projections']} voxel projections")


if __name__ == "__main__":
    main()
