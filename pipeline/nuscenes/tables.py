"""Read the nuScenes JSON tables of one version folder, index them by token and check their links.

No nuscenes-devkit: the 13 tables (plus the optional lidarseg.json) are plain JSON lists of rows with a
``token`` field; this module loads them with :mod:`json`, indexes rows by token, and validates what the ingest
stage relies on. Every problem raises :class:`langocc.errors.DataError` with a one-line message naming the table
file and the offending token.

Tables that ingest does not read (annotations, categories, ...) are only checked for existence and loaded on
first access, so a real ``v1.0-trainval`` (about 1.2 M annotation rows) costs no time or memory for them.
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
from typing import Any, Iterable, Optional

from langocc.errors import DataError

log = logging.getLogger(__name__)

TABLE_NAMES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
"""The 13 tables every nuScenes version folder holds (``<name>.json``)."""

OPTIONAL_TABLES = ("lidarseg",)

VERSION_PATTERN = re.compile(r"^v1\.0-[A-Za-z0-9_]+$")

# (table, field, target table, may be empty) links that ingest follows.
_LINKS = (
    ("scene", "log_token", "log", False),
    ("scene", "first_sample_token", "sample", False),
    ("scene", "last_sample_token", "sample", False),
    ("sample", "scene_token", "scene", False),
    ("sample", "prev", "sample", True),
    ("sample", "next", "sample", True),
    ("sample_data", "sample_token", "sample", False),
    ("sample_data", "ego_pose_token", "ego_pose", False),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", False),
    ("sample_data", "prev", "sample_data", True),
    ("sample_data", "next", "sample_data", True),
    ("calibrated_sensor", "sensor_token", "sensor", False),
    ("lidarseg", "sample_data_token", "sample_data", False),
)


REQUIRED_FIELDS = {
    "scene": ("name", "log_token", "first_sample_token", "last_sample_token"),
    "sample": ("scene_token", "timestamp", "prev", "next"),
    "sample_data": ("sample_token", "ego_pose_token", "calibrated_sensor_token", "filename", "timestamp",
                    "is_key_frame", "prev", "next"),
    "calibrated_sensor": ("sensor_token", "translation", "rotation"),
    "sensor": ("channel", "modality"),
    "ego_pose": ("translation", "rotation", "timestamp"),
    "log": (),
    "lidarseg": ("sample_data_token", "filename"),
}
"""Fields (besides ``token``) that ingest reads from every row of a table; a row without one is a DataError."""

STRING_FIELDS = ("name", "filename", "channel", "modality")
"""Required fields that must hold a non-empty string."""


def available_versions(dataroot: str) -> list[str]:
    """Version folders (``v1.0-*``) present in a dataroot, sorted."""
    if not os.path.isdir(dataroot):
        return []
    return sorted(d for d in os.listdir(dataroot) if VERSION_PATTERN.match(d) and os.path.isdir(os.path.join(dataroot, d)))


class NuScenesTables:
    """The JSON tables of ``DATAROOT/<version>/``, indexed by token.

    ``tables[name]`` is the list of rows; ``get(name, token)`` one row; ``index(name)`` the token -> row dict.
    Construction checks the version and that every table file exists; :meth:`validate` checks links and poses.
    """

    def __init__(self, dataroot: str, version: str):
        self.dataroot = os.path.abspath(dataroot)
        self.version = version
        if not VERSION_PATTERN.match(version):
            raise DataError(
                f"unknown version {version!r}: expected v1.0-<name>; found in {self.dataroot}: "
                f"{', '.join(available_versions(self.dataroot)) or 'none'}"
            )
        self.table_dir = os.path.join(self.dataroot, version)
        if not os.path.isdir(self.table_dir):
            raise DataError(
                f"unknown version {version!r}: no folder {self.table_dir}; versions present: "
                f"{', '.join(available_versions(self.dataroot)) or 'none'}"
            )
        for name in TABLE_NAMES:
            path = self.table_path(name)
            if not os.path.isfile(path):
                raise DataError(f"missing table {path}: a nuScenes version folder holds all of {', '.join(TABLE_NAMES)}")
        self._rows: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}

    # ------------------------------------------------------------------ loading
    def table_path(self, name: str) -> str:
        return os.path.join(self.table_dir, f"{name}.json")

    def rows(self, name: str) -> list[dict]:
        """All rows of a table (loaded and checked on first access); an absent optional table is empty."""
        if name not in self._rows:
            path = self.table_path(name)
            if name in OPTIONAL_TABLES and not os.path.isfile(path):
                self._rows[name] = []
            else:
                self._rows[name] = load_table(path)
        return self._rows[name]

    def index(self, name: str) -> dict[str, dict]:
        """token -> row of a table."""
        if name not in self._index:
            idx: dict[str, dict] = {}
            for row in self.rows(name):
                tok = row["token"]
                if tok in idx:
                    raise DataError(f"duplicate token {tok} in {self.table_path(name)}")
                idx[tok] = row
            self._index[name] = idx
        return self._index[name]

    def get(self, name: str, token: str) -> dict:
        """One row by token; a DataError naming table and token when absent."""
        row = self.index(name).get(token)
        if row is None:
            raise DataError(f"dangling token {token!r}: not in {self.table_path(name)}")
        return row

    # --------------------------------------------------------------- validation
    def validate(self) -> None:
        """Check the fields and links ingest follows and that every pose is finite.

        Raises DataError for: a row without a field of :data:`REQUIRED_FIELDS` (or an empty / non-string
        :data:`STRING_FIELDS` value), a token field pointing at no row (empty prev/next allowed), a non-finite or
        zero-norm rotation / non-finite translation in ego_pose or calibrated_sensor, a non-finite camera
        intrinsic, or a non-integer timestamp.
        """
        for table, fields in REQUIRED_FIELDS.items():
            if table in OPTIONAL_TABLES and not os.path.isfile(self.table_path(table)):
                continue
            for row in self.rows(table):
                _check_fields(row, fields, self.table_path(table))
        for table, field, target, may_be_empty in _LINKS:
            if table in OPTIONAL_TABLES and not os.path.isfile(self.table_path(table)):
                continue
            target_index = self.index(target)
            for row in self.rows(table):
                tok = row.get(field)
                if tok is None:
                    raise DataError(f"{self.table_path(table)}: row {row['token']} has no field {field!r}")
                if tok == "" and may_be_empty:
                    continue
                if tok not in target_index:
                    raise DataError(
                        f"dangling token {tok!r}: {table}.json row {row['token']} field {field} points at no row "
                        f"of {self.table_path(target)}"
                    )
        for row in self.rows("ego_pose"):
            _check_pose(row, self.table_path("ego_pose"))
            _check_timestamp(row, self.table_path("ego_pose"))
        for row in self.rows("calibrated_sensor"):
            _check_pose(row, self.table_path("calibrated_sensor"))
            K = row.get("camera_intrinsic") or []
            if not all(math.isfinite(float(v)) for r in K for v in r):
                raise DataError(f"non-finite camera_intrinsic in {self.table_path('calibrated_sensor')} row {row['token']}")
        for name in ("sample", "sample_data"):
            for row in self.rows(name):
                _check_timestamp(row, self.table_path(name))

    # ------------------------------------------------------------ convenience
    def scene_by_name(self) -> dict[str, dict]:
        return {row["name"]: row for row in self.rows("scene")}

    def lidarseg_by_sample_data(self) -> dict[str, dict]:
        return {row["sample_data_token"]: row for row in self.rows("lidarseg")}


def load_table(path: str, require_token: bool = True) -> list[dict]:
    """The rows of a nuScenes table file (a JSON list of objects; each with a ``token`` unless ``require_token`` is
    false); a missing or malformed file is a one-line :class:`DataError` naming it."""
    try:
        with open(path, "rb") as f:
            rows = json.load(f)
    except FileNotFoundError:
        raise DataError(f"missing table {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"malformed table {path}: {exc}") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and (not require_token or "token" in r)
                                             for r in rows):
        what = " with a 'token' field" if require_token else ""
        raise DataError(f"malformed table {path}: expected a JSON list of rows{what}")
    return rows


def _check_fields(row: dict, fields: Iterable[str], path: str) -> None:
    for name in fields:
        if name not in row:
            raise DataError(f"{path}: row {row['token']} has no field {name!r}")
        if name in STRING_FIELDS and not (isinstance(row[name], str) and row[name]):
            raise DataError(f"{path}: row {row['token']} field {name!r} must be a non-empty string, got {row[name]!r}")


def _finite(values: Iterable[Any]) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


def _check_pose(row: dict, path: str) -> None:
    t, q = row.get("translation"), row.get("rotation")
    if t is None or q is None or len(t) != 3 or len(q) != 4 or not _finite(t) or not _finite(q):
        raise DataError(f"non-finite pose in {path} row {row['token']}: translation={t} rotation={q}")
    if sum(float(v) ** 2 for v in q) < 1e-12:
        raise DataError(f"zero rotation quaternion in {path} row {row['token']}")


def _check_timestamp(row: dict, path: str) -> None:
    ts: Optional[Any] = row.get("timestamp")
    if not isinstance(ts, int) or isinstance(ts, bool):
        raise DataError(f"bad timestamp {ts!r} in {path} row {row['token']}: expected integer microseconds")
