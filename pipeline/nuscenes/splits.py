"""Which split (train / val / test / mini_train / mini_val) a scene belongs to.

Order of sources: ``DATAROOT/splits.json`` (written by ``langocc synth``: ``{"train": [names], "val": [...]}``),
else the official nuScenes scene-name lists (``official_splits.json``, the data of nuscenes-devkit 1.2.0's
``nuscenes/utils/splits.py``), else ``"unknown"``.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from importlib import resources

from langocc.errors import DataError

UNKNOWN = "unknown"


@lru_cache(maxsize=None)
def official_splits() -> dict[str, tuple[str, ...]]:
    """The official nuScenes split lists: split name -> scene names."""
    text = resources.files(__package__).joinpath("official_splits.json").read_text()
    return {k: tuple(v) for k, v in json.loads(text)["splits"].items()}


def _official_candidates(version: str) -> tuple[str, ...]:
    if version.endswith("-mini"):
        return ("mini_train", "mini_val")
    if version.endswith("-test"):
        return ("test",)
    return ("train", "val", "test")


class SplitResolver:
    """Maps scene names to split names for one dataroot and version."""

    def __init__(self, dataroot: str, version: str):
        path = os.path.join(dataroot, "splits.json")
        self.source = "official"
        self._by_scene: dict[str, str] = {}
        if os.path.isfile(path):
            try:
                with open(path) as f:
                    splits = json.load(f)
            except (OSError, json.JSONDecodeError) as exc:
                raise DataError(f"malformed split file {path}: {exc}") from None
            if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
                raise DataError(f"malformed split file {path}: expected {{split: [scene names]}}")
            self.source = path
            for split, names in splits.items():
                for name in names:
                    self._by_scene.setdefault(str(name), str(split))
        else:
            table = official_splits()
            for split in _official_candidates(version):
                for name in table[split]:
                    self._by_scene.setdefault(name, split)

    def split_of(self, scene_name: str) -> str:
        return self._by_scene.get(scene_name, UNKNOWN)
