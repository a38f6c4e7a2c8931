"""POP-3D-format open-vocabulary retrieval benchmark files of a synthetic world.

Layout (``schemas/retrieval_benchmark.v1.json``), under ``DATAROOT/retrieval/``:
``retrieval_anns_{all,train,val,test}.csv`` with one line ``token;split;ann_path;pts_path;query`` per sample and no
header line, as POP-3D writes them (token = nuScenes sample token; paths relative to ``retrieval/``),
``annotations/{token}__retrieval.npy`` (uint8 0/1 per point of the sample's LIDAR_TOP keyframe cloud) and
``matching_points/{token}__points.npy`` (int64 indices of the points that project into some camera with depth > 1 m).

Queries are object descriptions of the world (e.g. "a red hatchback"), never the paper's vocabulary prompts;
the positives are the points of every instance of the sample whose description equals the query. Samples of
training scenes have split 'train'. In a world with test scenes every sample has its scene's split; in one without,
the samples of the validation scenes alternate 'val' and 'test'.
"""
from __future__ import annotations

from pathlib import Path

from langocc.schemas import load_schema

from .files import write_bytes


def assign_splits(rows: list[dict]) -> list[dict]:
    """Rows (scene order) with 'scene_split' -> rows with the POP-3D 'split' column."""
    out, n_heldout = [], 0
    has_test = any(r["scene_split"] == "test" for r in rows)
    for r in rows:
        if r["scene_split"] == "train" or has_test:
            split = r["scene_split"]
        else:
            split = "val" if n_heldout % 2 == 0 else "test"
            n_heldout += 1
        out.append({"token": r["token"], "split": split, "ann_path": r["ann_path"], "pts_path": r["pts_path"],
                    "query": r["query"]})
    return out


def write_benchmark(root: Path, rows: list[dict]) -> None:
    """Write the four CSV files, without a header line (the .npy files are written per sample by the scene
    renderer)."""
    schema = load_schema("retrieval_benchmark.v1")
    cols, sep = schema["csv"]["columns"], schema["csv"]["delimiter"]
    assert not schema["csv"]["header"], "POP-3D's files have no header line"
    for query in ("\n", sep):
        bad = [r["query"] for r in rows if query in r["query"]]
        assert not bad, f"query contains a separator: {bad[0]!r}"
    for name in ("all", "train", "val", "test"):
        sel = [r for r in rows if name == "all" or r["split"] == name]
        text = "".join(sep.join(str(r[c]) for c in cols) + "\n" for r in sel)
        write_bytes(root / "retrieval" / f"retrieval_anns_{name}.csv", text.encode())
