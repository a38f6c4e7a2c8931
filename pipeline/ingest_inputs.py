"""The inputs of one scene: its files resolved and stat'ed before anything is written, and the records its
fingerprint is built from.

Synthetic worlds add ``synthetic/instances.json`` (the instance table, attached to each MCAP) and
``synthetic/instances/<channel>/<stem>.png|.bin`` beside every sample file (per-pixel and per-point instance ids).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Optional

from langocc.errors import DataError
from langocc.pipeline.nuscenes import files
from langocc.pipeline.nuscenes.annotations import AnnotationIndex
from langocc.pipeline.nuscenes.scenes import ScenePlan, SensorSample
from langocc.pipeline.nuscenes.splits import SplitResolver
from langocc.pipeline.records import LIDAR_NAME

SYNTHETIC_DIR = "synthetic"
INSTANCE_TABLE = os.path.join(SYNTHETIC_DIR, "instances.json")


@dataclass
class SceneInputs:
    """Absolute input paths of one scene, resolved and stat'ed before writing."""

    plan: ScenePlan
    split: str
    instances: Optional[list[dict]]
    instance_paths: dict[str, str]  # sample_data token -> synthetic instance file
    lidarseg_paths: dict[str, str]  # sample_data token -> lidarseg .bin
    occ_paths: dict[str, str]  # sample token -> labels.npz
    stats: list[tuple[str, int, int]]  # (path relative to its root, size, mtime_ns)
    boxes: dict[str, list[dict]] = field(default_factory=dict)  # sample token -> its sample_annotation boxes


def instance_path(dataroot: str, s: SensorSample) -> str:
    """synthetic/instances/<channel>/<stem>.png|.bin beside the nuScenes sample file."""
    base = os.path.basename(s.filename)
    stem = base.split(".", 1)[0]
    ext = ".png" if s.modality == "camera" else ".bin"
    return os.path.join(dataroot, SYNTHETIC_DIR, "instances", s.channel, stem + ext)


def load_instance_table(dataroot: str) -> Optional[list[dict]]:
    """Rows of ``synthetic/instances.json`` (a list, ``{"instances": [...]}`` or an id -> row map), or None when the
    dataroot has none (real nuScenes)."""
    path = os.path.join(dataroot, INSTANCE_TABLE)
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            table = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"malformed instance table {path}: {exc}") from None
    if isinstance(table, dict) and isinstance(table.get("instances"), list):
        table = table["instances"]
    if isinstance(table, dict):
        rows = []
        for key, row in table.items():
            if not isinstance(row, dict):
                raise DataError(f"malformed instance table {path}: entry {key} is not an object")
            rows.append({"id": int(key), **row} if "id" not in row else dict(row))
        table = rows
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise DataError(f"malformed instance table {path}: expected a list of objects or an id -> object map")
    return table


def scene_instances(table: Optional[list[dict]], plan: ScenePlan) -> Optional[list[dict]]:
    """The rows of one scene (rows naming no scene belong to every scene)."""
    if table is None:
        return None
    keys = ("scene", "scene_name", "scene_token")
    return [r for r in table if not any(k in r for k in keys) or any(r.get(k) in (plan.scene_name, plan.scene_token) for k in keys)]


def relative_path(path: str, root: str) -> str:
    """``os.path.relpath(path, root)`` for a path joined under root, without relpath's cost (abspath of both)."""
    prefix = root.rstrip(os.sep) + os.sep
    rel = path[len(prefix):]
    if not path.startswith(prefix) or "//" in rel or f"{os.sep}." in os.sep + rel:
        return os.path.relpath(path, root)
    return rel


def all_samples(plan: ScenePlan) -> list[SensorSample]:
    """Every sensor sample of a plan: the keyframes' then the sweeps."""
    return [s for kf in plan.keyframes for s in kf.sensors.values()] + list(plan.sweeps)


def resolve_inputs(plan: ScenePlan, dataroot: str, lidarseg: dict[str, dict], instance_table: Optional[list[dict]],
                   occ3d_dir: Optional[str], splits: SplitResolver,
                   annotations: Optional[AnnotationIndex] = None) -> SceneInputs:
    """Every input file of a scene, stat'ed (DataError naming the first missing one): the sample files, the
    synthetic instance files (keyframes always, sweeps when present), the keyframes' lidarseg files and, with
    ``occ3d_dir``, the keyframes' Occ3D labels. ``lidarseg``: sample_data token -> lidarseg row; ``annotations``:
    the boxes of each keyframe (none without)."""
    root = dataroot
    synthetic = instance_table is not None
    instance_paths, lidarseg_paths, occ_paths, stats = {}, {}, {}, []

    def stat(path: str, rel_root: str, what: str) -> None:
        try:
            size, mtime = files.file_stat(path)
        except DataError:
            raise DataError(f"missing {what} {path}") from None
        stats.append((relative_path(path, rel_root), size, mtime))

    keyframe_tokens = {s.sample_data_token for kf in plan.keyframes for s in kf.sensors.values()}
    for s in all_samples(plan):
        stat(os.path.join(root, s.filename), root, f"file of sample_data {s.sample_data_token}:")
        if synthetic:
            p = instance_path(root, s)
            if s.sample_data_token in keyframe_tokens or os.path.isfile(p):  # sweeps: only when present
                stat(p, root, f"synthetic instance file of sample_data {s.sample_data_token}:")
                instance_paths[s.sample_data_token] = p
        if s.channel == LIDAR_NAME and s.sample_data_token in keyframe_tokens and s.sample_data_token in lidarseg:
            p = os.path.join(root, lidarseg[s.sample_data_token]["filename"])
            stat(p, root, f"lidarseg file of sample_data {s.sample_data_token}:")
            lidarseg_paths[s.sample_data_token] = p
    if occ3d_dir is not None:
        for kf in plan.keyframes:
            p = os.path.join(occ3d_dir, plan.scene_name, kf.sample_token, "labels.npz")
            stat(p, occ3d_dir, f"Occ3D labels of sample {kf.sample_token}:")
            occ_paths[kf.sample_token] = p
    return SceneInputs(
        plan=plan,
        split=splits.split_of(plan.scene_name),
        instances=scene_instances(instance_table, plan),
        instance_paths=instance_paths,
        lidarseg_paths=lidarseg_paths,
        occ_paths=occ_paths,
        stats=stats,
        boxes={kf.sample_token: annotations.boxes(kf.sample_token) for kf in plan.keyframes} if annotations is not None else {},
    )


def plan_record(plan: ScenePlan) -> dict:
    """A JSON-able copy of a plan (what :func:`dataclasses.asdict` gives, without its deep copies)."""
    rec = dict(vars(plan))
    rec["keyframes"] = [{**vars(kf), "sensors": {c: vars(s) for c, s in kf.sensors.items()}} for kf in plan.keyframes]
    rec["sweeps"] = [vars(s) for s in plan.sweeps]
    return rec


def canonical(obj) -> bytes:
    """Compact, key-sorted JSON bytes (what fingerprints hash)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
