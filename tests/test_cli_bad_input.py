"""Bad input to the CLI ends with one clear line and exit code 2, never a traceback: one test per class of case
(a table row without a required field, an output folder that cannot be written, an option out of its range, a
config value out of its range, an empty query text, a missing optional dependency)."""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys

import pytest
from click.testing import CliRunner

from langocc.cli.main import cli
from ingest.minimal_dataroot import load_table, save_table, write_minimal_dataroot


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    return write_minimal_dataroot(str(tmp_path_factory.mktemp("bad_input") / "dataroot"))


@pytest.fixture
def dataroot_copy(dataroot, tmp_path):
    root = tmp_path / "dataroot"
    shutil.copytree(dataroot.root, root)
    return root, dataroot.version


def _one_error_line(output: str, prefix: str = "error:") -> str:
    """The single line of ``output`` that starts with ``prefix`` (case-insensitive); no traceback."""
    assert "Traceback" not in output, output
    lines = [line for line in output.splitlines() if line.lower().startswith(prefix)]
    assert len(lines) == 1, output
    return lines[0]


def _invoke(*args: str):
    return CliRunner().invoke(cli, list(args))


def test_a_sample_data_row_without_filename_names_table_row_and_field(dataroot_copy, tmp_path):
    root, version = dataroot_copy
    rows = load_table(str(root), "sample_data", version)
    del rows[3]["filename"]
    save_table(str(root), "sample_data", rows, version)
    r = _invoke("ingest", "--dataroot", str(root), "--version", version, "--out", str(tmp_path / "out"))
    assert r.exit_code == 2
    line = _one_error_line(r.output)
    assert "sample_data.json" in line and rows[3]["token"] in line and "'filename'" in line
    rows[3]["filename"] = ""
    save_table(str(root), "sample_data", rows, version)
    r = _invoke("ingest", "--dataroot", str(root), "--version", version, "--out", str(tmp_path / "out"))
    assert r.exit_code == 2 and "non-empty string" in _one_error_line(r.output)


def _without_root_privileges(cmd: list[str]) -> list[str]:
    """``cmd`` run so that permission bits apply: as is for a normal user; for root, with the capabilities that
    override them dropped (capsh)."""
    if os.geteuid() != 0:
        return cmd
    capsh = shutil.which("capsh")
    if capsh is None:
        pytest.skip("running as root without capsh: folder permissions do not apply")
    return [capsh, "--drop=cap_dac_override,cap_dac_read_search,cap_fowner", "--", "-c", shlex.join(cmd)]


@pytest.mark.parametrize("inside", [True, False], ids=["out-is-read-only", "parent-is-read-only"])
def test_a_read_only_out_folder_is_one_line_naming_the_folder(dataroot, tmp_path, inside):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    out = ro if inside else ro / "mcap"
    cmd = [sys.executable, "-m", "langocc.cli.main", "ingest", "--dataroot", dataroot.root, "--version",
           dataroot.version, "--out", str(out)]
    try:
        proc = subprocess.run(_without_root_privileges(cmd), capture_output=True, text=True, timeout=300)
    finally:
        ro.chmod(0o755)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    line = _one_error_line(proc.stderr)
    assert "permission denied" in line and f"(folder {ro})" in line
    assert os.listdir(ro) == []  # nothing half-written


@pytest.mark.parametrize("option", [["--workers", "0"], ["--num-shards", "0"], ["--shard-index", "-1"]])
def test_ingest_option_out_of_range_names_the_option(tmp_path, option):
    r = _invoke("ingest", "--dataroot", str(tmp_path), "--version", "v1.0-mini", "--out", str(tmp_path / "o"),
                *option)
    assert r.exit_code == 2
    assert option[0] in _one_error_line(r.output, prefix="error: invalid value")


@pytest.mark.parametrize("pair, key", [("train.batch_size=0", "train.batch_size"), ("train.lr=-1", "train.lr"),
                                       ("grid.shape=[0,0,0]", "grid.shape"),
                                       ("render.far=0.01", "render.near"),
                                       ("train.ema_decay=1.5", "train.ema_decay")])
def test_a_config_value_out_of_range_is_one_line_naming_the_key(tmp_path, pair, key):
    # the config is loaded (and checked) before the cache is opened: no cache needed
    r = _invoke("train", "--cache", str(tmp_path / "cache"), "--config", "tiny", "--out", str(tmp_path / "run"),
                "--set", pair)
    assert r.exit_code == 2
    line = _one_error_line(r.output)
    assert key in line and "out of range" in line
    assert not (tmp_path / "run").exists()


def test_train_flags_go_through_the_same_checks(tmp_path):
    r = _invoke("train", "--cache", str(tmp_path / "cache"), "--config", "tiny", "--out", str(tmp_path / "run"),
                "--workers", "-1")
    assert r.exit_code == 2 and "data.workers" in _one_error_line(r.output)


@pytest.mark.parametrize("texts", [[""], ["a car", "  "]])
def test_query_with_an_empty_text_is_one_line(tmp_path, texts):
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(b"")
    r = _invoke("query", "--checkpoint", str(ckpt), "--cache", str(tmp_path), "--sample", "tok", *texts)
    assert r.exit_code == 2
    assert "is empty" in _one_error_line(r.output, prefix="error: invalid value for texts")


def test_a_missing_optional_dependency_names_the_extra_to_install(tmp_path, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "open_clip" else find_spec(name, *a))
    r = _invoke("embed-text", "--teacher", "maskclip", "--checkpoint", str(tmp_path / "ViT-B-16.pt"), "a car")
    assert r.exit_code == 2
    assert "pip install 'langocc[maskclip]'" in _one_error_line(r.output)
