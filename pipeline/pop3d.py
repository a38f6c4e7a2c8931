"""Reader of POP-3D-format open-vocabulary retrieval benchmarks (layout: ``schemas/retrieval_benchmark.v1.json``).

Files under the benchmark folder (``DATAROOT/retrieval`` for synthetic worlds, the POP-3D release for nuScenes)::

    retrieval_anns_{all,train,val,test}.csv      lines ``token;split;ann_path;pts_path;query`` (no header; one accepted)
    annotations/{token}__retrieval.npy           uint8 label per LiDAR point of the keyframe sweep (file order)
    matching_points/{token}__points.npy          int64 indices of the points visible in at least one camera

``token`` names the keyframe (the sample token; the evaluation also accepts the LIDAR_TOP sample_data token).
``ann_path`` is the label file and ``pts_path`` the matching-points file, both relative to the benchmark folder
(or, failing that, to its parent). A missing matching-points file means "visibility unknown": mAP (v) then
equals mAP for that query.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from langocc.errors import DataError

SPLITS = ("all", "train", "val", "test")
FIELDS = ("token", "split", "ann_path", "pts_path", "query")


def _layout() -> dict:
    """The benchmark layout, ``schemas/retrieval_benchmark.v1.json``."""
    from langocc.schemas import load_schema

    return load_schema("retrieval_benchmark.v1")


@dataclass(frozen=True)
class RetrievalEntry:
    """One benchmark sample: a text query with binary labels on one keyframe's LiDAR sweep."""

    token: str
    split: str
    query: str
    ann_path: Path
    pts_path: str
    matching_path: Optional[Path]

    def labels(self, n_points: Optional[int] = None) -> np.ndarray:
        """(N,) bool label per LiDAR point; DataError if unreadable or (when given) not ``n_points`` long."""
        arr = _load_npy(self.ann_path, self.token)
        arr = arr.reshape(-1)
        if n_points is not None and arr.shape[0] != n_points:
            raise DataError(f"{self.ann_path}: {arr.shape[0]} labels but the sweep of {self.token} has {n_points} points")
        return arr.astype(bool)

    def visible_indices(self, n_points: Optional[int] = None) -> Optional[np.ndarray]:
        """(K,) int64 indices of the camera-visible points, or None when the benchmark has no matching file."""
        if self.matching_path is None:
            return None
        idx = _load_npy(self.matching_path, self.token).reshape(-1).astype(np.int64)
        if n_points is not None and idx.size and (idx.min() < 0 or idx.max() >= n_points):
            raise DataError(f"{self.matching_path}: point index out of range for {n_points} points of {self.token}")
        return idx


def _load_npy(path: Path, token: str) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"retrieval benchmark file missing for {token}: {path}") from None
    except (ValueError, OSError) as exc:
        raise DataError(f"{path}: not a readable .npy file ({exc})") from None


def _resolve(root: Path, rel: str) -> Path:
    p = Path(rel)
    if p.is_absolute():
        return p
    for base in (root, root.parent):
        if (base / p).exists():
            return base / p
    return root / p


def read_benchmark(retrieval_dir: Path, split: str = "all") -> list[RetrievalEntry]:
    """All entries of ``retrieval_anns_{split}.csv`` in file order.

    Raises DataError when the folder or CSV is missing or a line does not have the five fields.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    root = Path(retrieval_dir)
    layout = _layout()
    spec = layout["csv"]
    columns = list(spec["columns"])
    if columns != list(FIELDS):
        raise DataError(f"retrieval schema lists columns {columns}; this reader reads {list(FIELDS)}")
    path = root / f"retrieval_anns_{split}.csv"
    if not path.is_file():
        raise DataError(f"no retrieval benchmark file {path} (expected POP-3D layout retrieval_anns_{{all,train,val,test}}.csv)")
    delimiter = spec.get("delimiter", ";")
    matching_tpl = layout["matching_points"]["path"]
    entries = []
    with open(path, newline="") as f:
        for lineno, row in enumerate(csv.reader(f, delimiter=delimiter), start=1):
            if not row or all(not c.strip() for c in row):
                continue
            if lineno == 1 and [c.strip() for c in row[:5]] == columns:
                continue  # a header line: POP-3D's files have none, other writers add one
            if len(row) < 5:
                raise DataError(f"{path}:{lineno}: expected 5 fields {';'.join(columns)}, got {len(row)}")
            token, sp, ann, pts = (c.strip() for c in row[:4])
            query = delimiter.join(row[4:]).strip()
            mpath = _resolve(root, pts) if pts else _resolve(root, matching_tpl.format(token=token))
            if not mpath.is_file():
                alt = _resolve(root, matching_tpl.format(token=token))
                mpath = alt if alt.is_file() else None
            entries.append(
                RetrievalEntry(token=token, split=sp, query=query, ann_path=_resolve(root, ann), pts_path=pts,
                               matching_path=mpath)
            )
    return entries
