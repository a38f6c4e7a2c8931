"""Shared by the feature benchmarks: a synthetic world ingested to MCAP in a work folder (reused when present), and
a two-class vocabulary that keeps the text tower's work small."""
from __future__ import annotations

import argparse
import os

SMALL_VOCABULARY = """name: bench
classes:
  - {name: car, occ3d_index: 4, prompts: [car]}
  - {name: background, occ3d_index: 0, prompts: [sky]}
"""


def add_world_args(ap: argparse.ArgumentParser, scenes: int, frames: int, image_scale: float) -> None:
    """The world options every feature benchmark takes (``--workdir`` reuses a world built there before)."""
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--scenes", type=int, default=scenes)
    ap.add_argument("--frames", type=int, default=frames)
    ap.add_argument("--image-scale", type=float, default=image_scale)


def world_mcap(workdir: str, scenes: int = 2, frames: int = 4, image_scale: float = 0.5, seed: int = 0) -> str:
    """MCAP dir of a ``langocc synth`` world (``scenes`` x ``frames`` keyframes at ``image_scale``)."""
    from langocc.pipeline.ingest import Ingest, IngestConfig
    from langocc.pipeline.synth import SynthConfig, generate_dataroot

    tag = f"world-{scenes}x{frames}-scale{image_scale}-seed{seed}"
    root = os.path.join(workdir, tag, "dataroot")
    mcap = os.path.join(workdir, tag, "mcap")
    if not os.path.isfile(os.path.join(root, "splits.json")):
        generate_dataroot(SynthConfig(scenes=scenes, frames=frames, seed=seed, image_scale=image_scale, workers=2),
                          root)
    if not os.path.isfile(os.path.join(mcap, "manifest.json")):
        Ingest(IngestConfig(dataroot=root, version="v1.0-synth", out_dir=mcap, occ3d_dir=os.path.join(root, "gts"))
               ).run()
    return mcap


def small_vocabulary(workdir: str) -> str:
    """Path of :data:`SMALL_VOCABULARY` written into ``workdir``."""
    path = os.path.join(workdir, "bench_vocabulary.yaml")
    with open(path, "w") as f:
        f.write(SMALL_VOCABULARY)
    return path
