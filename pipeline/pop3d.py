"""Reader of POP-3D-format open-vocabulary retrieval benchmarks (layout: ``schemas/retrieval_benchmark.v1.json``).

Files under the benchmark folder (``DATAROOT/retrieval`` for synthetic worlds, the POP-3D release for nuScenes)::

    retrieval_anns_{all,train,val,test}.csv      lines ``token;split;ann_path;pts_path;query``
    annotations/{token}__retrieval.npy           binary label per LiDAR point of the keyframe sweep
    matching_points/{token}__points.npy          indices of the points visible in at least one camera

``token`` names the keyframe (its sample token, or the LIDAR_TOP sample_data token as in POP-3D's release; the
evaluation matches either). ``ann_path`` / ``pts_path`` are relative to the benchmark folder or, failing that,
to its parent (the dataroot). Points are read through the MCAP reader, never from ``pts_path``; it is kept for
reference only.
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
    """The benchmark layout from ``schemas/retrieval_benchmark.v1.json`` (defaults when the schema is absent)."""
    try:
        from langocc.schemas import load_schema

        return load_schema("retrieval_benchmark.v1")
    except (ValueError, FileNotFoundError):
        return {}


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
    csv_name = layout.get("csv", {}).get("file", "retrieval_anns_{split}.csv") if isinstance(layout.get("csv"), dict) else "retrieval_anns_{split}.csv"
    path = root / csv_name.format(split=split)
    if not path.is_file():
        raise DataError(f"no retrieval benchmark file {path} (expected POP-3D layout retrieval_anns_{{all,train,val,test}}.csv)")
    matching_tpl = "matching_points/{token}__points.npy"
    entries = []
    with open(path, newline="") as f:
        for lineno, row in enumerate(csv.reader(f, delimiter=";"), start=1):
            if not row or all(not c.strip() for c in row):
                continue
            if lineno == 1 and row[0].strip() == "token":
                continue  # header line
            if len(row) < 5:
                raise DataError(f"{path}:{lineno}: expected 5 fields token;split;ann_path;pts_path;query, got {len(row)}")
            token, sp, ann, pts = (c.strip() for c in row[:4])
            query = ";".join(row[4:]).strip()
            mpath = _resolve(root, matching_tpl.format(token=token))
            entries.append(
                RetrievalEntry(
                    token=token,
                    split=sp,
                    query=query,
                    ann_path=_resolve(root, ann),
                    pts_path=pts,
                    matching_path=mpath if mpath.exists() else None,
                )
            )
    return entries
