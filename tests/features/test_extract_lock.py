"""Two extract-features runs into one folder: the second is refused with one line naming the folder and the first
run's pid, the first run's temp files survive, and the lock of a dead run is taken over."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from fixtures.cache import TINY_CACHE_IMAGE_SIZE, constant_teacher

from langocc.cli.main import cli
from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.locks import FolderInUseError, RunLock, remove_stale_temp_files

# A run that stops after its first keyframe (its shard's temp file open) until the file GATE.go appears.
HELD_RUN = r"""
import sys, time
from pathlib import Path
from langocc.pipeline.extract_features import ExtractConfig, run_extraction

mcap, out, gate, tests, h, w = sys.argv[1:]
sys.path.insert(0, tests)
from fixtures.cache import constant_teacher

def hold(n_images):
    Path(gate + ".started").touch()
    while not Path(gate + ".go").exists():
        time.sleep(0.05)

run_extraction(ExtractConfig(mcap_dir=mcap, out_dir=out, image_size=(int(h), int(w))), teacher=constant_teacher(),
               on_images=hold)
"""
TESTS_DIR = str(Path(__file__).resolve().parents[1])


def _cfg(mcap, out, **kw) -> ExtractConfig:
    return ExtractConfig(mcap_dir=str(mcap), out_dir=str(out), image_size=TINY_CACHE_IMAGE_SIZE, **kw)


def _wait_for(pred, proc, what: str, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while not pred():
        assert proc.poll() is None, f"the first run ended early ({what})"
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.05)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_second_run_is_refused_while_the_first_writes(tiny_mcap_dir, tmp_path):
    out, gate = tmp_path / "cache", str(tmp_path / "gate")
    first = subprocess.Popen([sys.executable, "-c", HELD_RUN, str(tiny_mcap_dir), str(out), gate, TESTS_DIR,
                              *map(str, TINY_CACHE_IMAGE_SIZE)])
    teacher = constant_teacher()
    try:
        temp = f"*.arrow.tmp-{first.pid}"
        _wait_for(lambda: Path(gate + ".started").exists() and list((out / "shards").glob(temp)), first,
                  "the first run's temp shard")
        r = CliRunner().invoke(cli, ["extract-features", "--mcap", str(tiny_mcap_dir), "--out", str(out),
                                     "--image-size", "64x112"])
        assert r.exit_code == 2, r.output
        line = r.output.strip()
        assert "\n" not in line and str(out) in line and f"pid {first.pid}" in line, r.output
        with pytest.raises(FolderInUseError, match=f"pid {first.pid}"):
            run_extraction(_cfg(tiny_mcap_dir, out), teacher=teacher)
        with pytest.raises(FolderInUseError, match=f"another split \\(pid {first.pid}"):
            run_extraction(_cfg(tiny_mcap_dir, out, num_shards=2), teacher=teacher)
        assert list((out / "shards").glob(temp)), "a refused run removed the live run's temp file"
    finally:
        Path(gate + ".go").touch()
        assert first.wait(timeout=600) == 0
    FeatureCache(out, verify=True)
    assert not list(out.rglob("*.tmp-*"))
    # the first run is gone, its pid still in the lock file: the next run takes the lock over
    lock = out / ".lock.extract-features.shard0-of-1"
    assert lock.read_text().strip() == str(first.pid)
    again = run_extraction(_cfg(tiny_mcap_dir, out), teacher=teacher)
    assert not again.written and again.manifest


def test_a_stale_lock_is_taken_over(tmp_path):
    (tmp_path / "lock").write_text(f"{_dead_pid()}\n")
    with RunLock(tmp_path, "lock", "run"):
        assert (tmp_path / "lock").read_text().strip() == str(os.getpid())
        with RunLock(tmp_path, "lock", "run"):  # re-entrant within the process
            pass


def test_cleanup_keeps_a_live_writers_temp_file(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = _dead_pid()
        for pid in (live.pid, dead):
            (tmp_path / f"s.arrow.tmp-{pid}").write_bytes(b"x")
        remove_stale_temp_files(tmp_path / "s.arrow")
        assert sorted(p.name for p in tmp_path.iterdir()) == [f"s.arrow.tmp-{live.pid}"]
    finally:
        live.kill()
        live.wait()
