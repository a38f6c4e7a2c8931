"""Runs against a baseline on retrieval AP (v), split by whether the query's objects move (synthetic worlds).

A query counts as *moving* when one of its positive LiDAR points lies on an instance the world moves (the scene's
instance table in the MCAP, ``synthetic_instances.v2`` field ``moving``; the point's instance id from the
keyframe's LiDAR instance ids). For each run (``NAME=PATH[#ROW][+PATH[#ROW]...]`` as in ``seeds_vs_baseline.py``)
it prints the mean over the moving and over the static queries of ``ap_run(q) - ap_base(q)``, on the queries with
an AP (v) in every run (session 27: the previous keyframes lifted beside the current one lose on moving objects)::

    python benchmarks/retrieval_by_motion.py --mcap W/mcap --retrieval W/dataroot/retrieval \\
        --baseline "F1=EVAL+EVAL_TEST" "F3=EVAL_F3+EVAL_F3_TEST" ...
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from langocc.pipeline.evaluate import _mcap_index
from langocc.pipeline.mcap_reader import open_scene
from langocc.pipeline.pop3d import read_benchmark

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seeds_vs_baseline import aligned_aps, read_joined  # noqa: E402


def moving_queries(mcap_dir: Path, retrieval_dir: Path) -> dict[str, bool]:
    """Query token -> whether a positive point of it lies on a moving instance, for every scene of the MCAP folder
    and the entries of ``retrieval_anns_all.csv`` (all splits; a token's split does not change its objects)."""
    entries = {}
    for e in read_benchmark(retrieval_dir, "all"):
        entries.setdefault(e.token, []).append(e)
    out: dict[str, bool] = {}
    for name, path in sorted(_mcap_index(mcap_dir).items()):
        with open_scene(path) as scene:
            table = scene.info.instances or []
            if table and "moving" not in table[0]:
                raise SystemExit(f"error: {path}: its instance table has no 'moving' field (synthetic_instances.v2)")
            moving = {int(r["id"]) for r in table if r.get("moving")}
            for kf in scene.keyframes():
                es = entries.get(kf.sample_token, []) + (entries.get(kf.lidar.sample_data_token, [])
                                                          if kf.lidar is not None else [])
                for e in es:
                    if kf.lidar.instance_ids is None:
                        raise SystemExit(f"error: {path}: keyframe {kf.sample_token} has no LiDAR instance ids "
                                         "(a synthetic world's MCAP is needed)")
                    ids = np.asarray(kf.lidar.instance_ids, dtype=np.int64)
                    pos = np.unique(ids[e.labels(len(ids)).astype(bool)])
                    out[e.token] = bool(moving.intersection(int(i) for i in pos))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mcap", type=Path, required=True)
    ap.add_argument("--retrieval", type=Path, required=True)
    ap.add_argument("--baseline", required=True, help="NAME=PATH[#ROW][+PATH[#ROW]...]")
    ap.add_argument("runs", nargs="+", help="NAME=PATH[#ROW][+PATH[#ROW]...]")
    args = ap.parse_args(argv)
    base = read_joined(args.baseline)
    runs = [read_joined(s) for s in args.runs]
    tokens, b, r = aligned_aps(base[1], [x[1] for x in runs], [args.baseline, *args.runs])
    flags = moving_queries(args.mcap, args.retrieval)
    missing = [t for t in tokens if t not in flags]
    if missing:
        raise SystemExit(f"error: query token {missing[0]} is in no keyframe of {args.mcap}")
    mv = np.array([flags[t] for t in tokens])
    print(f"| run | mAP (v) | moving queries (n = {int(mv.sum())}): mean change | static (n = {int((~mv).sum())}) |")
    print("|---|---|---|---|")
    print(f"| {base[0]} (baseline) | {100 * b.mean():.1f} | - | - |")
    for (name, _), aps in zip(runs, r):
        d = aps - b
        print(f"| {name} | {100 * aps.mean():.1f} | {100 * d[mv].mean():+.1f} | {100 * d[~mv].mean():+.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
