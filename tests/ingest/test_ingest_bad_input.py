"""Bad input: one-line DataError naming the file or token, exit code 2, finished scenes intact, no temp files."""
from __future__ import annotations

import glob
import json
import os

import pytest
from click.testing import CliRunner
from minimal_dataroot import load_table, save_table

from langocc.cli.main import cli
from langocc.pipeline.ingest import read_manifest


def _run(d, out, *extra):
    args = ["ingest", "--dataroot", d.root, "--version", d.version, "--occ3d", d.occ3d_dir, "--out", str(out), *extra]
    return CliRunner().invoke(cli, args)


def _error_line(result) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = [l for l in result.output.splitlines() if l.startswith("error:")]
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output
    return lines[0]


def _no_temp_files(out) -> None:
    assert not glob.glob(os.path.join(str(out), "*.tmp-*")), os.listdir(out)


def _scene_files(d, scene_index: int, suffix: str) -> list[dict]:
    samples = {r["token"] for r in load_table(d.root, "sample") if r["scene_token"] == f"scene-{scene_index}"}
    return [r for r in load_table(d.root, "sample_data") if r["sample_token"] in samples and r["is_key_frame"] and r["filename"].endswith(suffix)]


def test_missing_table(minimal_copy, tmp_path):
    os.remove(os.path.join(minimal_copy.root, minimal_copy.version, "sample_annotation.json"))
    line = _error_line(_run(minimal_copy, tmp_path / "out"))
    assert "missing table" in line and "sample_annotation.json" in line


def test_unknown_version(minimal_copy, tmp_path):
    result = CliRunner().invoke(cli, ["ingest", "--dataroot", minimal_copy.root, "--version", "v1.0-nosuch", "--out", str(tmp_path)])
    line = _error_line(result)
    assert "v1.0-nosuch" in line and minimal_copy.version in line
    result = CliRunner().invoke(cli, ["ingest", "--dataroot", minimal_copy.root, "--version", "trainval", "--out", str(tmp_path)])
    assert "unknown version 'trainval'" in _error_line(result)


def test_dangling_token(minimal_copy, tmp_path):
    rows = load_table(minimal_copy.root, "sample_data")
    rows[5]["ego_pose_token"] = "no-such-ego-pose"
    save_table(minimal_copy.root, "sample_data", rows)
    line = _error_line(_run(minimal_copy, tmp_path / "out"))
    assert "no-such-ego-pose" in line and rows[5]["token"] in line and "ego_pose.json" in line


def test_non_finite_pose(minimal_copy, tmp_path):
    rows = load_table(minimal_copy.root, "ego_pose")
    rows[3]["translation"][1] = float("nan")
    save_table(minimal_copy.root, "ego_pose", rows)
    line = _error_line(_run(minimal_copy, tmp_path / "out"))
    assert "non-finite pose" in line and rows[3]["token"] in line


@pytest.mark.parametrize("damage", ["missing", "truncated", "not_jpeg"])
def test_bad_jpeg_in_second_scene_keeps_first(minimal_copy, tmp_path, damage):
    out = tmp_path / "out"
    sd = _scene_files(minimal_copy, 1, ".jpg")[4]
    path = os.path.join(minimal_copy.root, sd["filename"])
    data = open(path, "rb").read()
    if damage == "missing":
        os.remove(path)
    else:
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2] if damage == "truncated" else b"GIF89a" + data[6:])
    line = _error_line(_run(minimal_copy, out))
    assert path in line
    assert sd["token"] in line if damage == "missing" else ("JPEG" in line)
    _no_temp_files(out)
    manifest = read_manifest(str(out))
    assert list(manifest["scenes"]) == ["scene-0000"]
    assert os.path.isfile(out / "scene-0000.mcap") and not os.path.exists(out / "scene-0001.mcap")
    assert os.path.isfile(out / "ingest_config.shard0.json")  # recorded once the first scene was final


def test_a_run_whose_first_scene_fails_leaves_no_files(minimal_copy, tmp_path):
    out = tmp_path / "out"
    sd = _scene_files(minimal_copy, 0, ".jpg")[2]
    path = os.path.join(minimal_copy.root, sd["filename"])
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    assert path in _error_line(_run(minimal_copy, out))
    assert sorted(os.listdir(out)) in ([], [".manifest.lock"]), os.listdir(out)


def test_failed_rerun_leaves_finished_scenes_byte_identical(minimal_copy, tmp_path):
    out = tmp_path / "out"
    assert _run(minimal_copy, out).exit_code == 0
    before = {n: (out / f"{n}.mcap").read_bytes() for n in minimal_copy.scene_names}
    manifest_before = (out / "manifest.json").read_text()
    lid = _scene_files(minimal_copy, 1, ".pcd.bin")[1]
    path = os.path.join(minimal_copy.root, lid["filename"])
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[:-7])  # not a whole number of float32 x5 points
    line = _error_line(_run(minimal_copy, out))
    assert "truncated LiDAR sweep" in line and path in line
    _no_temp_files(out)
    assert {n: (out / f"{n}.mcap").read_bytes() for n in minimal_copy.scene_names} == before
    assert (out / "manifest.json").read_text() == manifest_before


def test_bad_occ3d_and_labels(minimal_copy, tmp_path):
    d = minimal_copy
    occ = os.path.join(d.occ3d_dir, "scene-0000", "sample-0-1", "labels.npz")
    os.remove(occ)
    line = _error_line(_run(d, tmp_path / "a"))
    assert occ in line and "sample-0-1" in line
    _no_temp_files(tmp_path / "a")
    # lidarseg with the wrong point count
    seg = next(r for r in load_table(d.root, "lidarseg"))
    with open(os.path.join(d.root, seg["filename"]), "ab") as f:
        f.write(b"\x00")
    result = CliRunner().invoke(cli, ["ingest", "--dataroot", d.root, "--version", d.version, "--out", str(tmp_path / "b")])
    assert "lidarseg" in _error_line(result)
    _no_temp_files(tmp_path / "b")


def test_broken_sample_chain_and_unknown_scene(minimal_copy, tmp_path):
    result = _run(minimal_copy, tmp_path / "a", "--scenes", "scene-0000,scene-9999")
    assert "scene-9999" in _error_line(result)
    rows = load_table(minimal_copy.root, "scene")
    rows[0]["nbr_samples"] = 7
    save_table(minimal_copy.root, "scene", rows)
    line = _error_line(_run(minimal_copy, tmp_path / "b"))
    assert "scene-0000" in line and "nbr_samples" in line


def test_malformed_table(minimal_copy, tmp_path):
    path = os.path.join(minimal_copy.root, minimal_copy.version, "ego_pose.json")
    with open(path, "w") as f:
        f.write(json.dumps([{"token": "a"}])[:-3])
    line = _error_line(_run(minimal_copy, tmp_path))
    assert "malformed table" in line and path in line


def test_bad_jpeg_with_parallel_workers(minimal_copy, tmp_path):
    out = tmp_path / "out"
    sd = _scene_files(minimal_copy, 0, ".jpg")[2]
    path = os.path.join(minimal_copy.root, sd["filename"])
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[:-10])
    line = _error_line(_run(minimal_copy, out, "--workers", "2"))
    assert "truncated JPEG" in line and path in line
    _no_temp_files(out)
    assert list(read_manifest(str(out))["scenes"]) == ["scene-0001"]
    assert not os.path.exists(out / "scene-0000.mcap")


@pytest.mark.parametrize("damage", ["truncated", "wrong_shape"])
def test_malformed_occ3d_labels(minimal_copy, tmp_path, damage):
    import numpy as np

    occ = os.path.join(minimal_copy.occ3d_dir, "scene-0001", "sample-1-2", "labels.npz")
    if damage == "truncated":
        data = open(occ, "rb").read()
        open(occ, "wb").write(data[: len(data) // 2])
    else:
        z = np.zeros((200, 200, 8), np.uint8)
        np.savez_compressed(occ, semantics=z, mask_lidar=z, mask_camera=z)
    out = tmp_path / "out"
    line = _error_line(_run(minimal_copy, out))
    assert occ in line and ("malformed" in line or "shape" in line)
    _no_temp_files(out)
    assert list(read_manifest(str(out))["scenes"]) == ["scene-0000"]
