"""``langocc synth``: a deterministic procedural driving world written in the nuScenes on-disk format.

Plus Occ3D-nuScenes labels (``gts/``), a POP-3D retrieval benchmark (``retrieval/``) and synthetic-only instance
files (``synthetic/``). See ``docs/synthetic-world.md``. Modules: world (the world model), layout (drawing a
scene), ground (road and ground geometry), objects (primitive models), meshes, raycast (Embree), shading,
camera_render, lidar, occ3d_labels, nuscenes_tables, retrieval_benchmark, scene_render (one scene), writer (the
whole dataroot). The object descriptions are in :mod:`langocc.pipeline.formats.phrases`.
"""
from .config import SynthConfig
from .writer import SynthSummary, generate_dataroot

__all__ = ["SynthConfig", "SynthSummary", "generate_dataroot"]
