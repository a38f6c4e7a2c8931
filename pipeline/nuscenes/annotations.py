"""The 3D boxes of each keyframe: ``sample_annotation`` rows with their category names resolved.

nuScenes keeps a box's category on its instance (``sample_annotation.instance_token`` -> ``instance.category_token``
-> ``category.name``). :class:`AnnotationIndex` reads ``sample_annotation.json`` once (for a real ``v1.0-trainval``
the largest table, 1.2 M rows) and keeps per sample token only what a box needs: its two tokens, its category and
its 10 numbers (one float64 array for the whole table), so the parsed rows are freed again. A row that lacks a
field, points at no instance or category, or holds a non-finite value is a DataError naming the table file and
token.
"""
from __future__ import annotations

import hashlib
import math
import struct
from collections import defaultdict

import numpy as np

from langocc.errors import DataError
from langocc.pipeline.nuscenes.tables import NuScenesTables, load_table

BOX_FIELDS = ("token", "sample_token", "instance_token", "translation", "size", "rotation")
"""The sample_annotation fields a box is made of."""


class AnnotationIndex:
    """sample token -> boxes of that keyframe (:meth:`boxes`), in table order."""

    def __init__(self, tables: NuScenesTables):
        path = tables.table_path("sample_annotation")
        categories = {row["token"]: row.get("name", "") for row in tables.rows("category")}
        category_of = {}
        for row in tables.rows("instance"):
            name = categories.get(row.get("category_token"))
            if name is None:
                raise DataError(f"{tables.table_path('instance')}: row {row.get('token')} has category_token "
                                f"{row.get('category_token')!r}, not in {tables.table_path('category')}")
            category_of[row["token"]] = name
        self._tokens: dict[str, list[tuple[str, str, str]]] = defaultdict(list)
        self._rows_of: dict[str, list[int]] = defaultdict(list)
        values, order = [], []
        for row in load_table(path, require_token=False):
            missing = [f for f in BOX_FIELDS if f not in row]
            if missing:
                raise DataError(f"{path}: row {row.get('token')} has no field {missing[0]!r}")
            category = category_of.get(row["instance_token"])
            if category is None:
                raise DataError(f"dangling token {row['instance_token']!r}: sample_annotation.json row {row['token']} "
                                f"field instance_token points at no row of {tables.table_path('instance')}")
            t, size, q = row["translation"], row["size"], row["rotation"]
            if not (isinstance(t, list) and isinstance(size, list) and isinstance(q, list)
                    and len(t) == 3 and len(size) == 3 and len(q) == 4):
                _numbers(row, path)  # raises, naming the field
            self._tokens[row["sample_token"]].append((row["token"], row["instance_token"], category))
            self._rows_of[row["sample_token"]].append(len(values))
            values.append(t + size + q)
            order.append(row)
        try:
            self._values = np.asarray(values, dtype=np.float64).reshape(-1, 10)
        except (TypeError, ValueError):  # a value that is no number: find its row
            for row in order:
                _numbers(row, path)
            raise DataError(f"{path}: translation / size / rotation values that are not numbers") from None
        for i in np.flatnonzero(~np.isfinite(self._values).all(axis=1))[:1]:
            _numbers(order[int(i)], path)

    def boxes(self, sample_token: str) -> list[dict]:
        """The boxes of one keyframe: dicts ``{token, instance_token, category, translation [x, y, z] m (box
        centre, world frame), size [w, l, h] m, rotation [w, x, y, z]}``; empty when it has none."""
        rows = self._tokens.get(sample_token, [])
        values = self._values[self._rows_of[sample_token]].tolist() if rows else []
        return [{"token": t, "instance_token": i, "category": c, "translation": v[0:3], "size": v[3:6], "rotation": v[6:10]}
                for (t, i, c), v in zip(rows, values)]


_DOUBLES = struct.Struct("<10d")


def boxes_digest(boxes: dict[str, list[dict]]) -> str:
    """sha256 (hex) of the boxes of a scene's keyframes (sample token -> boxes, in order): per keyframe its token,
    per box its tokens and category (NUL-separated) and its 10 numbers as little-endian doubles. What the ingest
    fingerprint records (a canonical JSON of the rows costs ~20x more)."""
    h = hashlib.sha256()
    for sample_token, rows in boxes.items():
        h.update(sample_token.encode() + b"\n")
        for b in rows:
            h.update(f'{b["token"]}\0{b["instance_token"]}\0{b["category"]}\0'.encode())
            h.update(_DOUBLES.pack(*b["translation"], *b["size"], *b["rotation"]))
    return h.hexdigest()


def _numbers(row: dict, path: str) -> list[float]:
    """translation (3), size (3) and rotation (4) of a row as 10 finite floats; a DataError naming the row and
    field otherwise (the slow path: rows are checked all at once first)."""
    out: list[float] = []
    for name, n in (("translation", 3), ("size", 3), ("rotation", 4)):
        values = row[name]
        try:
            floats = [float(v) for v in values]
        except (TypeError, ValueError):
            floats = []
        if len(floats) != n or not all(math.isfinite(v) for v in floats):
            raise DataError(f"{path}: row {row['token']} field {name} is {values!r}; expected {n} finite numbers")
        out += floats
    return out
