"""benchmarks/retrieval_by_motion.py on the tiny world: moving flags from the MCAP against the dataroot's own files."""
import json
import os
from pathlib import Path

import numpy as np
from fixtures.benchmarks import benchmark_module

from langocc.pipeline.pop3d import read_benchmark


def _flags_from_dataroot(root: Path) -> dict:
    """The same flags read the other way: the nuScenes sample_data table, the LiDAR instance-id files and the
    instance table of the dataroot (docs/synthetic-world.md), not the MCAP."""
    version = next(p for p in root.iterdir() if p.name.startswith("v1.0-"))
    lidar = {}
    for r in json.loads((version / "sample_data.json").read_text()):
        if "LIDAR_TOP" in r["filename"]:
            lidar[r["token"]] = lidar[r["sample_token"]] = r
    moving = {d["id"] for d in json.loads((root / "synthetic" / "instances.json").read_text())["instances"]
              if d["moving"]}
    out = {}
    for e in read_benchmark(root / "retrieval", "all"):
        stem = os.path.basename(lidar[e.token]["filename"]).replace(".pcd.bin", "")
        ids = np.fromfile(root / "synthetic" / "instances" / "LIDAR_TOP" / f"{stem}.bin", dtype=np.uint16)
        out[e.token] = bool(moving.intersection(int(i) for i in np.unique(ids[e.labels(len(ids)).astype(bool)])))
    return out


def test_moving_flags_match_the_dataroot_and_the_table_splits_the_change(tiny_dataroot, tiny_mcap_dir, tmp_path,
                                                                          capsys):
    root = Path(tiny_dataroot)
    with benchmark_module("retrieval_by_motion") as mod:
        flags = mod.moving_queries(Path(tiny_mcap_dir), root / "retrieval")
        assert flags == _flags_from_dataroot(root) and len(flags) >= 2
        tokens = sorted(flags)
        flags[tokens[0]], flags[tokens[1]] = True, False  # both kinds, whatever the tiny world moves

        def write(name, ap_of):
            q = [{"token": t, "query": "q", "split": "val", "ap": ap_of(t), "ap_visible": ap_of(t), "n_points": 10,
                  "n_in_grid": 10, "n_visible": 10, "n_positive_in_grid": 1, "n_positive_visible": 1}
                 for t in tokens[:2]]
            (tmp_path / f"{name}.json").write_text(json.dumps({"row": {"per_query": q}}))
            return f"{name}={tmp_path / name}.json#row"
        mod.moving_queries = lambda *a: flags
        base = write("base", lambda t: 0.5)
        run = write("run", lambda t: 0.8 if flags[t] else 0.4)
        assert mod.main(["--mcap", str(tiny_mcap_dir), "--retrieval", str(root / "retrieval"), "--baseline", base,
                         run]) == 0
    out = capsys.readouterr().out
    assert "| run | 60.0 | +30.0 | -10.0 |" in out and "moving queries (n = 1)" in out
