"""Multi-process training: torchrun with 2 CPU processes (gloo) keeps the replicas identical, splits the scenes,
and only rank 0 writes the run's files."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from langocc.pipeline.formats.checkpoint import load_checkpoint


def test_torchrun_two_processes_gloo(tmp_path):
    worker = Path(__file__).with_name("ddp_worker.py")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(worker), str(tmp_path)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["world"] == 2 and r["backend"] == "gloo" and r["ddp"] and r["steps"] == 3 for r in ranks)
    assert ranks[0]["checksum"] == pytest.approx(ranks[1]["checksum"], rel=0, abs=1e-9)  # replicas stay in sync
    assert not set(ranks[0]["scenes"]) & set(ranks[1]["scenes"])  # each rank streams its own scenes
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["step"] == 3 and state["world_size"] == 2
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3]  # written once (rank 0), not twice
