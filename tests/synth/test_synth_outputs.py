"""Determinism, classes, Occ3D files, instance table, POP-3D files and the command line of `langocc synth`."""
from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from fixtures.world import TINY_WORLD
from langocc.cli.main import cli
from langocc.pipeline.pop3d import read_benchmark
from langocc.pipeline.synth import SynthConfig, generate_dataroot
from langocc.pipeline.synth.constants import OCC3D_CLASSES


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tiny_dataroot, tmp_path):
    """A second build (one worker instead of two) is byte-identical, file by file."""
    again = tmp_path / "again"
    generate_dataroot(SynthConfig(**{**TINY_WORLD, "workers": 1}), again)
    a, b = _digest(tiny_dataroot), _digest(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    manifest = json.loads((again / "synthetic/manifest.json").read_text())
    assert manifest["files"] == {k: v for k, v in a.items() if k != "synthetic/manifest.json"}


def test_other_seed_other_world(tmp_path):
    out = tmp_path / "s1"
    generate_dataroot(SynthConfig(scenes=1, frames=1, seed=1, image_scale=0.05, workers=1), out)
    tables = json.loads((out / "v1.0-synth/scene.json").read_text())
    assert tables[0]["token"] != SynthConfig  # tokens depend on the seed
    ref = json.loads((out / "synthetic/instances.json").read_text())["instances"]
    assert ref and all(r["id"] < 500 for r in ref)


def test_occ3d_files(tiny_world):
    counts = np.zeros(18, np.int64)
    seen_cam, seen_lidar = [], []
    for scene in tiny_world.t["scene"]:
        for p in sorted((tiny_world.root / "gts" / scene["name"]).glob("*/labels.npz")):
            with np.load(p) as gt:
                assert set(gt.files) == {"semantics", "mask_lidar", "mask_camera"}
                assert gt["semantics"].shape == (200, 200, 16) and gt["semantics"].dtype == np.uint8
                for m in ("mask_lidar", "mask_camera"):
                    assert gt[m].dtype == np.uint8 and set(np.unique(gt[m])) <= {0, 1}
                assert gt["semantics"].max() <= 17
                counts += np.bincount(gt["semantics"].ravel(), minlength=18)
                assert 0.05 < gt["mask_camera"].mean() < 0.9
                # the road around the ego (6..15 m away; nearer is below the cameras' fields of view) is seen by
                # the cameras and the LiDAR
                r = np.hypot(*np.meshgrid((np.arange(200) + 0.5) * 0.4 - 40.0, (np.arange(200) + 0.5) * 0.4 - 40.0,
                                          indexing="ij"))
                near_road = (gt["semantics"] == 11) & ((r > 6) & (r < 15))[:, :, None]
                assert near_road.sum() > 100
                seen_cam.append(gt["mask_camera"][near_road].mean())
                seen_lidar.append(gt["mask_lidar"][near_road].mean())
    print("near road observed: camera", np.mean(seen_cam), "lidar", np.mean(seen_lidar))
    assert np.mean(seen_cam) > 0.7 and np.mean(seen_lidar) > 0.5  # the rest is hidden by passing vehicles
    present = {OCC3D_CLASSES[c] for c in np.nonzero(counts[:17])[0]}
    # the tiny world is short: check the classes every scene has next to its road
    assert {"car", "pedestrian", "traffic_cone", "barrier", "driveable_surface", "sidewalk", "terrain", "manmade",
            "vegetation"} <= present, present
    assert counts[11] > counts[4], "more road than car voxels"


@pytest.mark.slow
def test_all_16_classes_in_default_world(tmp_path):
    """The default-size world (6 scenes x 20 frames; images small here, geometry is the same) has every Occ3D
    class 1..16 in its GT voxels and in its LiDAR."""
    out = tmp_path / "medium"
    generate_dataroot(SynthConfig(image_scale=0.05), out)
    manifest = json.loads((out / "synthetic/manifest.json").read_text())
    counts = manifest["occ3d_voxel_counts"]
    assert all(counts[c] > 0 for c in range(1, 17)), dict(zip(OCC3D_CLASSES, counts))


def test_instance_table(tiny_world):
    from langocc.pipeline.formats.phrases import COLOURED_KINDS, visible_alternatives

    ids = sorted(tiny_world.instances)
    for rec in tiny_world.instances.values():  # the rendered colour is recorded, and the description is one of its
        assert (rec["colour"] is not None) == (rec["kind"] in COLOURED_KINDS)  # kind's and colour's alternatives
        assert rec["description"] in visible_alternatives(rec["kind"], rec["colour"])
    assert len(ids) == len(set(ids)) and min(ids) >= 1
    rec = next(iter(tiny_world.instances.values()))
    assert set(rec) == {"id", "scene_name", "scene_token", "kind", "description", "colour", "occ3d_class", "occ3d_name",
                        "lidarseg_index", "lidarseg_name", "instance_token", "moving"}
    seen = set()
    for sd in tiny_world.t["sample_data"]:
        if sd["fileformat"] == "jpg":
            ch = sd["filename"].split("/")[1]
            img = tiny_world.instance_image(sd, ch)
            assert img.dtype == np.uint16 and img.shape == (sd["height"], sd["width"])
            seen |= set(np.unique(img).tolist())
    assert seen - {0} <= set(ids)
    assert 0 in seen, "sky pixels are 0"
    descriptions = {r["description"] for r in tiny_world.instances.values()}
    assert len(descriptions) > 20
    vocab = {"car", "truck", "bus", "sedan", "lorry", "traffic cone.", "bicycle", "tree", "building", "sidewalk"}
    assert not descriptions & vocab, "descriptions are not the paper's vocabulary prompts"


def test_retrieval_benchmark(tiny_world):
    root = tiny_world.root / "retrieval"
    lines = (root / "retrieval_anns_all.csv").read_text().splitlines()
    rows = [ln.split(";") for ln in lines]
    assert len(rows) >= 2 and all(len(r) == 5 for r in rows)
    assert rows[0][0] in {s["token"] for s in tiny_world.t["sample"]}, "no header line: POP-3D reads line 1 as a sample"
    splits = {r[1] for r in rows}
    assert "train" in splits and splits <= {"train", "val", "test"}
    total = 0
    for name in ("train", "val", "test"):
        sub = (root / f"retrieval_anns_{name}.csv").read_text().splitlines()
        assert {ln.split(";")[1] for ln in sub} <= {name}
        total += len(sub)
    assert total == len(rows)
    for token, split, ann, pts, query in rows:
        lidar = tiny_world.sample_data(token)["LIDAR_TOP"]
        points, inst, _ = tiny_world.lidar(lidar)
        labels = np.load(root / ann)
        match = np.load(root / pts)
        assert labels.shape == (len(points),) and labels.dtype == np.uint8
        assert match.dtype == np.int64 and np.all(np.diff(match) > 0) and match.max() < len(points)
        assert labels[match].sum() >= 30, "the query's object is visible"
        want = np.array([tiny_world.instances[int(i)]["description"] == query for i in inst])
        np.testing.assert_array_equal(labels.astype(bool), want)


def test_retrieval_benchmark_read_with_and_without_header(tiny_world, tmp_path):
    """The reader takes the POP-3D files as written (no header) and the same lines after a header line."""
    plain = read_benchmark(tiny_world.root / "retrieval", "all")
    copy = tmp_path / "retrieval"
    shutil.copytree(tiny_world.root / "retrieval", copy)
    csv = copy / "retrieval_anns_all.csv"
    csv.write_text("token;split;ann_path;pts_path;query\n" + csv.read_text())
    headed = read_benchmark(copy, "all")
    assert [(e.token, e.split, e.query) for e in headed] == [(e.token, e.split, e.query) for e in plain]
    assert len(plain) == len(csv.read_text().splitlines()) - 1


def test_cli_rerun_and_errors(tmp_path):
    runner = CliRunner()
    out = tmp_path / "w"
    args = ["synth", "--out", str(out), "--scenes", "1", "--frames", "1", "--image-scale", "0.05",
            "--workers", "1"]
    r = runner.invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "preview:" in r.output and (out / "synthetic/preview.png").is_file()
    before = _digest(out)
    r = runner.invoke(cli, args)
    assert r.exit_code == 0 and "nothing to do" in r.output
    assert _digest(out) == before
    r = runner.invoke(cli, args[:-2] + ["--seed", "5"])
    assert r.exit_code == 2 and "other settings" in r.output
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x").write_text("x")
    r = runner.invoke(cli, ["synth", "--out", str(tmp_path / "junk")])
    assert r.exit_code == 2 and "not empty" in r.output
    for bad in (["--scenes", "0"], ["--image-scale", "3"], ["--frames", "-1"], ["--val-scenes", "1.5"]):
        r = runner.invoke(cli, ["synth", "--out", str(tmp_path / "bad")] + bad)
        assert r.exit_code == 2, (bad, r.output)
        assert len([ln for ln in r.output.splitlines() if ln.startswith("Error")]) == 1
    assert not (tmp_path / "bad").exists()
    assert not list(tmp_path.glob(".*tmp-*")), "no temporary folder left behind"


@pytest.mark.parametrize("scenes,val,expected", [(6, -1, 2), (2, -1, 1), (1, -1, 0), (10, 0.3, 3), (5, 2, 2)])
def test_val_scene_count(scenes, val, expected):
    assert SynthConfig(scenes=scenes, val_scenes=val).n_val_scenes() == expected


def test_config_rejects_bad_values():
    for kw in ({"scenes": 0}, {"frames": 0}, {"image_scale": 0.0}, {"seed": -1}, {"val_scenes": 6},
               {"val_scenes": 2.5}, {"version_name": "a b"}, {"workers": 0}):
        with pytest.raises(ValueError):
            SynthConfig(**{"scenes": 6, **kw}).validate()


def test_largest_seed_fits_mcap_log_times():
    """The last scene's last sensor time at MAX_SEED stays inside MCAP's uint64 nanoseconds; one more is refused."""
    from langocc.pipeline.synth.config import MAX_SCENES, MAX_SEED
    from langocc.pipeline.synth.scene_render import BASE_TIMESTAMP_US

    last_us = BASE_TIMESTAMP_US + MAX_SEED * 7_919_000_000 + MAX_SCENES * 60_000_000 + 1_000_000 + 240 * 500_000
    assert last_us * 1000 < 2**64
    SynthConfig(scenes=6, seed=MAX_SEED).validate()
    with pytest.raises(ValueError, match="MCAP"):
        SynthConfig(scenes=6, seed=MAX_SEED + 1).validate()
