"""nuScenes v1.0 JSON tables of a synthetic world (the fields, token links and units of the real dataset).

Scene-level records come from :func:`.scene_render.render_scene`; this module adds the dataset-wide tables
(sensor, category with the lidarseg ``index``, attribute, visibility), orders everything by scene and writes
``v1.0-<name>/<table>.json``.
"""
from __future__ import annotations

from pathlib import Path

from .constants import ATTRIBUTES, CAMERA_NAMES, LIDAR_NAME, LIDARSEG_CATEGORIES, LIDARSEG_DESCRIPTIONS, \
    VISIBILITY_LEVELS
from .files import make_token, write_json

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility", "lidarseg")
"""Every table file written under v1.0-<name>/ (lidarseg.json as nuScenes-lidarseg adds it)."""


def global_tables() -> dict[str, list[dict]]:
    """sensor, category (32 lidarseg categories with 'index'), attribute, visibility."""
    return {
        "sensor": [{"token": make_token("sensor", ch), "channel": ch,
                    "modality": "lidar" if ch == LIDAR_NAME else "camera"} for ch in (LIDAR_NAME,) + CAMERA_NAMES],
        "category": [{"token": make_token("category", name), "name": name,
                      "description": LIDARSEG_DESCRIPTIONS.get(name, name.replace(".", " ").replace("_", " ")),
                      "index": idx} for idx, name in enumerate(LIDARSEG_CATEGORIES)],
        "attribute": [{"token": make_token("attribute", name), "name": name, "description": desc}
                      for name, desc in ATTRIBUTES],
        "visibility": [{"token": tok, "level": level, "description": desc} for tok, level, desc in VISIBILITY_LEVELS],
    }


def write_tables(root: Path, version: str, scene_tables: list[dict[str, list[dict]]]) -> None:
    """Write every table of :data:`TABLES` (scene records concatenated in scene order)."""
    tables = global_tables()
    for name in TABLES:
        if name in tables:
            continue
        tables[name] = [rec for st in scene_tables for rec in st.get(name, [])]
    for name in TABLES:
        write_json(root / version / f"{name}.json", tables[name], indent=1)
