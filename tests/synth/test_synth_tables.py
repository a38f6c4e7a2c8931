"""nuScenes table integrity of the tiny world: every token link resolves, chains are consistent, files exist."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from langocc.pipeline.synth.constants import CAMERA_NAMES, LIDARSEG_CATEGORIES, nuscenes_calibration
from langocc.pipeline.synth.nuscenes_tables import TABLES

LINKS = {
    "calibrated_sensor": {"sensor_token": "sensor"},
    "ego_pose": {},
    "instance": {"category_token": "category", "first_annotation_token": "sample_annotation",
                 "last_annotation_token": "sample_annotation"},
    "log": {},
    "sample": {"scene_token": "scene", "prev": "sample", "next": "sample"},
    "sample_annotation": {"sample_token": "sample", "instance_token": "instance", "visibility_token": "visibility",
                          "prev": "sample_annotation", "next": "sample_annotation"},
    "sample_data": {"sample_token": "sample", "ego_pose_token": "ego_pose",
                    "calibrated_sensor_token": "calibrated_sensor", "prev": "sample_data", "next": "sample_data"},
    "scene": {"log_token": "log", "first_sample_token": "sample", "last_sample_token": "sample"},
    "lidarseg": {"sample_data_token": "sample_data"},
}


def test_all_tables_present(tiny_world):
    assert set(TABLES) <= set(tiny_world.t)
    for name in TABLES:
        tokens = [r["token"] for r in tiny_world.t[name]]
        assert len(tokens) == len(set(tokens)), f"duplicate tokens in {name}"


def test_every_link_resolves(tiny_world):
    for table, links in LINKS.items():
        for rec in tiny_world.t[table]:
            for field, target in links.items():
                if field in ("prev", "next") and rec[field] == "":
                    continue
                assert rec[field] in tiny_world.by_token[target], f"{table}.{field} -> {target} dangling"
    for rec in tiny_world.t["sample_annotation"]:
        for a in rec["attribute_tokens"]:
            assert a in tiny_world.by_token["attribute"]
    for rec in tiny_world.t["map"]:
        assert all(t in tiny_world.by_token["log"] for t in rec["log_tokens"])
        assert (tiny_world.root / rec["filename"]).is_file()


def _walk(by_token, first, key="next"):
    out, tok = [], first
    while tok:
        out.append(tok)
        tok = by_token[tok][key]
    return out


def test_sample_chains_and_scene_bounds(tiny_world):
    samples = tiny_world.by_token["sample"]
    for scene in tiny_world.t["scene"]:
        chain = _walk(samples, scene["first_sample_token"])
        assert chain[-1] == scene["last_sample_token"]
        assert len(chain) == scene["nbr_samples"]
        assert _walk(samples, scene["last_sample_token"], "prev") == chain[::-1]
        ts = [samples[t]["timestamp"] for t in chain]
        assert all(400_000 < b - a < 600_000 for a, b in zip(ts, ts[1:])), "keyframes at 2 Hz"
        assert all(samples[t]["scene_token"] == scene["token"] for t in chain)


def test_sample_data_per_sample(tiny_world):
    sd_by = tiny_world.by_token["sample_data"]
    for sample in tiny_world.t["sample"]:
        sds = tiny_world.sample_data(sample["token"])
        assert set(sds) == {"LIDAR_TOP", *CAMERA_NAMES}
        lidar = sds["LIDAR_TOP"]
        assert lidar["timestamp"] == sample["timestamp"], "sample timestamp = LiDAR keyframe timestamp"
        for ch, sd in sds.items():
            assert sd["is_key_frame"] is True
            ep = tiny_world.by_token["ego_pose"][sd["ego_pose_token"]]
            assert ep["timestamp"] == sd["timestamp"], "ego pose at the sensor timestamp"
            assert (tiny_world.root / sd["filename"]).is_file()
            if ch != "LIDAR_TOP":
                assert -50_000 <= sd["timestamp"] - sample["timestamp"] <= 0, "cameras fire within one revolution"
                assert sd["fileformat"] == "jpg" and sd["filename"].startswith(f"samples/{ch}/")
                img = cv2.imread(str(tiny_world.root / sd["filename"]))
                assert img.shape == (sd["height"], sd["width"], 3) == (90, 160, 3)
            else:
                assert sd["fileformat"] == "pcd" and sd["filename"].endswith(".pcd.bin")
            for key in ("prev", "next"):
                if sd[key]:
                    other = sd_by[sd[key]]
                    assert other["calibrated_sensor_token"] == sd["calibrated_sensor_token"]
                    assert (other["timestamp"] > sd["timestamp"]) == (key == "next")


def test_calibration_is_the_real_one(tiny_world):
    calib = nuscenes_calibration()
    sensors = {r["token"]: r for r in tiny_world.t["sensor"]}
    assert {s["channel"]: s["modality"] for s in sensors.values()} == {
        "LIDAR_TOP": "lidar", **{c: "camera" for c in CAMERA_NAMES}}
    per_scene = {}
    for cs in tiny_world.t["calibrated_sensor"]:
        ch = sensors[cs["sensor_token"]]["channel"]
        per_scene.setdefault(ch, 0)
        per_scene[ch] += 1
        np.testing.assert_allclose(cs["translation"], calib[ch]["translation"])
        np.testing.assert_allclose(cs["rotation"], calib[ch]["rotation"])
        if ch == "LIDAR_TOP":
            assert cs["camera_intrinsic"] == []
        else:
            K = np.array(cs["camera_intrinsic"])
            sx = 160 / 1600
            assert K[0, 0] == pytest.approx(calib[ch]["fx"] * sx) and K[1, 1] == pytest.approx(calib[ch]["fx"] * sx)
            assert K[0, 2] == pytest.approx(sx * (calib[ch]["cx"] + 0.5) - 0.5)
    assert set(per_scene.values()) == {len(tiny_world.t["scene"])}, "one calibrated_sensor per scene and channel"


def test_annotations(tiny_world):
    anns = tiny_world.t["sample_annotation"]
    assert anns, "objects near the ego are annotated"
    for inst in tiny_world.t["instance"]:
        chain = _walk(tiny_world.by_token["sample_annotation"], inst["first_annotation_token"])
        assert chain[-1] == inst["last_annotation_token"] and len(chain) == inst["nbr_annotations"]
        assert all(tiny_world.by_token["sample_annotation"][a]["instance_token"] == inst["token"] for a in chain)
    for a in anns:
        assert len(a["size"]) == 3 and all(s > 0 for s in a["size"])
        assert abs(np.linalg.norm(a["rotation"]) - 1) < 1e-9
        assert a["num_lidar_pts"] >= 0
    assert any(a["num_lidar_pts"] > 0 for a in anns)
    moving = {r["instance_token"] for r in tiny_world.instances.values() if r["moving"] and r["instance_token"]}
    assert moving, "some annotated objects move"
    moved = 0
    for inst in tiny_world.t["instance"]:
        if inst["token"] in moving and inst["nbr_annotations"] > 1:
            a = tiny_world.by_token["sample_annotation"][inst["first_annotation_token"]]
            b = tiny_world.by_token["sample_annotation"][a["next"]]
            moved += np.linalg.norm(np.subtract(a["translation"], b["translation"])) > 0.2
    assert moved > 0, "sample_annotations follow the moving objects"


def test_lidarseg_and_categories(tiny_world):
    cats = tiny_world.t["category"]
    assert [c["index"] for c in cats] == list(range(32))
    assert [c["name"] for c in cats] == list(LIDARSEG_CATEGORIES)
    lidar_sds = [sd for sd in tiny_world.t["sample_data"] if sd["fileformat"] == "pcd"]
    assert {r["sample_data_token"] for r in tiny_world.t["lidarseg"]} == {sd["token"] for sd in lidar_sds}
    for rec in tiny_world.t["lidarseg"]:
        assert rec["filename"] == f"lidarseg/v1.0-synth/{rec['sample_data_token']}_lidarseg.bin"
        sd = tiny_world.by_token["sample_data"][rec["sample_data_token"]]
        pts, inst, seg = tiny_world.lidar(sd)
        assert len(pts) == len(inst) == len(seg) > 10_000
        expected = np.array([tiny_world.instances[int(i)]["lidarseg_index"] for i in inst])
        np.testing.assert_array_equal(seg, expected)


def test_splits_and_occ3d_annotations(tiny_world):
    splits = json.loads((tiny_world.root / "splits.json").read_text())
    names = [s["name"] for s in tiny_world.t["scene"]]
    assert splits == {"train": names[:1], "val": names[1:]}
    ann = json.loads((tiny_world.root / "annotations.json").read_text())
    assert ann["train_split"] == splits["train"] and ann["val_split"] == splits["val"]
    for scene in tiny_world.t["scene"]:
        infos = ann["scene_infos"][scene["name"]]
        assert len(infos) == scene["nbr_samples"]
        for tok, info in infos.items():
            assert info["gt_path"] == f"gts/{scene['name']}/{tok}/labels.npz"
            assert (tiny_world.root / info["gt_path"]).is_file()


def test_scene_names_are_not_nuscenes_names(tiny_world, tiny_dataroot):
    """No synthetic scene name is in an official nuScenes split list (devkit / mmdet3d split helpers would label it
    by the real scene's split); the splits ingest assigns are those of splits.json."""
    from langocc.pipeline.nuscenes.splits import SplitResolver, official_splits
    from langocc.pipeline.synth import SynthConfig
    from langocc.pipeline.synth.config import MAX_SCENES
    from langocc.pipeline.synth.scene_render import scene_names

    official = {name for names in official_splits().values() for name in names}
    assert "scene-0002" in official and len(official) >= 1000
    every = [scene_names(SynthConfig(), i)["scene_name"] for i in range(MAX_SCENES)]
    assert len(set(every)) == MAX_SCENES and not set(every) & official
    names = [s["name"] for s in tiny_world.t["scene"]]
    assert names == every[:len(names)]
    splits = json.loads((tiny_world.root / "splits.json").read_text())
    resolver = SplitResolver(str(tiny_dataroot), "v1.0-synth")
    assert {n: resolver.split_of(n) for n in names} == {n: s for s, ns in splits.items() for n in ns}


def test_tables_pass_the_ingest_validator(tiny_dataroot):
    """The ingest stage's own nuScenes table loader accepts the world (links, poses, timestamps)."""
    from langocc.pipeline.nuscenes.tables import NuScenesTables

    NuScenesTables(str(tiny_dataroot), "v1.0-synth").validate()
