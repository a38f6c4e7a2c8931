"""The open vocabulary: Occ3D class -> text prompts (paper appendix), and the prompt templates.

``load_vocabulary()`` returns the shipped vocabulary (``langocc/data/vocabulary.yaml``, 17 classes incl.
``background``, 76 prompts); ``load_vocabulary(path)`` loads a user file of the same layout.
``load_templates(name)`` returns a template list of ``langocc/data/prompt_templates.yaml`` (``clip``: 85
templates; ``sentence``: 4 templates for the oracle's sentence encoder).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Optional, Union

import yaml

from langocc.errors import DataError

OCC3D_CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation",
)
"""Occ3D-nuScenes labels 0..16 (17 = free)."""


@dataclass(frozen=True)
class VocabularyClass:
    """One vocabulary class: its name, Occ3D label and the prompts that describe it."""

    name: str
    occ3d_index: int
    prompts: tuple[str, ...]


@dataclass(frozen=True)
class Vocabulary:
    """An ordered list of classes; prompts are enumerated class by class in file order."""

    name: str
    classes: tuple[VocabularyClass, ...]

    @property
    def prompts(self) -> list[str]:
        """All prompts, class by class (P entries)."""
        return [p for c in self.classes for p in c.prompts]

    @property
    def prompt_class_names(self) -> list[str]:
        """The class name of each prompt (P entries)."""
        return [c.name for c in self.classes for _ in c.prompts]

    @property
    def prompt_occ3d_indices(self) -> list[int]:
        """The Occ3D label of each prompt (P entries)."""
        return [c.occ3d_index for c in self.classes for _ in c.prompts]

    def class_by_name(self, name: str) -> VocabularyClass:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(name)

    def content_hash(self) -> str:
        """sha256 (hex, first 16 chars) of the (class, occ3d index, prompts) content, order included."""
        blob = json.dumps([[c.name, c.occ3d_index, list(c.prompts)] for c in self.classes], ensure_ascii=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _data_text(name: str) -> str:
    return resources.files("langocc.data").joinpath(name).read_text()


def load_vocabulary(path: Optional[Union[str, Path]] = None) -> Vocabulary:
    """Load a vocabulary YAML (``classes: [{name, occ3d_index, prompts: [...]}, ...]``); default: the paper's."""
    try:
        text = _data_text("vocabulary.yaml") if path is None else Path(path).read_text()
        raw = yaml.safe_load(text)
        classes = tuple(
            VocabularyClass(name=str(c["name"]), occ3d_index=int(c["occ3d_index"]),
                            prompts=tuple(str(p) for p in c["prompts"]))
            for c in raw["classes"]
        )
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise DataError(f"{path or 'vocabulary.yaml'}: not a vocabulary file ({exc})") from exc
    if not classes or any(not c.prompts for c in classes):
        raise DataError(f"{path or 'vocabulary.yaml'}: every class needs at least one prompt")
    if any(not 0 <= c.occ3d_index <= 16 for c in classes):
        raise DataError(f"{path or 'vocabulary.yaml'}: occ3d_index must be in 0..16")
    return Vocabulary(name=str(raw.get("name", Path(path).stem if path else "langocc-occ3d")), classes=classes)


def load_templates(name: str = "clip") -> list[str]:
    """Prompt templates (each contains one ``{}``) from ``langocc/data/prompt_templates.yaml``."""
    table = yaml.safe_load(_data_text("prompt_templates.yaml"))
    if name not in table:
        raise ValueError(f"unknown template set {name!r}; known: {sorted(table)}")
    return list(table[name])
