"""synth -> ingest -> reader on the tiny synthetic world: values equal the tables, geometry agrees across the chain."""
from __future__ import annotations

import json
import os

import numpy as np
from geometry_check import measure

from langocc.geometry import make_transform
from langocc.pipeline.ingest import Ingest, IngestConfig
from langocc.pipeline.mcap_reader import list_scenes, open_scene

VERSION = "v1.0-synth"


def _table(root, name):
    with open(os.path.join(root, VERSION, f"{name}.json")) as f:
        return {r["token"]: r for r in json.load(f)}


def test_round_trip_equals_tables(tiny_dataroot, tiny_mcap_dir):
    root = str(tiny_dataroot)
    sd, ep, cs = _table(root, "sample_data"), _table(root, "ego_pose"), _table(root, "calibrated_sensor")
    samples, scenes = _table(root, "sample"), _table(root, "scene")
    with open(os.path.join(root, "splits.json")) as f:
        splits = json.load(f)
    paths = list_scenes(str(tiny_mcap_dir))
    assert len(paths) == len(scenes) == 2
    n_cams = 0
    for path in paths:
        with open_scene(path) as scene:
            info = scene.info
            assert scenes[info.scene_token]["name"] == info.scene_name
            assert info.split in splits and info.scene_name in splits[info.split]
            assert info.n_keyframes == scenes[info.scene_token]["nbr_samples"]
            assert info.instances and all(r["scene_name"] == info.scene_name for r in info.instances)
            kfs = list(scene.keyframes())
            assert len(kfs) == info.n_keyframes and [k.index for k in kfs] == list(range(len(kfs)))
            assert all(a.timestamp_us < b.timestamp_us for a, b in zip(kfs, kfs[1:]))
            for kf in kfs:
                assert samples[kf.sample_token]["scene_token"] == info.scene_token
                assert len(kf.cameras) == 6
                for cam in list(kf.cameras.values()) + [kf.lidar]:
                    row = sd[cam.sample_data_token]
                    assert row["sample_token"] == kf.sample_token and row["is_key_frame"]
                    assert cam.timestamp_us == row["timestamp"]
                    e, c = ep[row["ego_pose_token"]], cs[row["calibrated_sensor_token"]]
                    np.testing.assert_allclose(cam.T_world_ego, make_transform(e["translation"], e["rotation"]), rtol=0, atol=1e-9)
                    T_ego_sensor = cam.T_ego_lidar if cam is kf.lidar else cam.T_ego_cam
                    np.testing.assert_allclose(T_ego_sensor, make_transform(c["translation"], c["rotation"]), rtol=0, atol=1e-12)
                    with open(os.path.join(root, row["filename"]), "rb") as f:
                        raw = f.read()
                    if cam is kf.lidar:
                        np.testing.assert_array_equal(cam.points, np.frombuffer(raw, np.float32).reshape(-1, 5))
                        assert cam.lidarseg is not None and cam.lidarseg.shape == (len(cam.points),)
                        assert cam.instance_ids is not None and cam.instance_ids.shape == (len(cam.points),)
                    else:
                        assert cam.jpeg == raw  # passed through, never re-encoded
                        np.testing.assert_allclose(cam.K, np.array(c["camera_intrinsic"]), rtol=0, atol=1e-12)
                        assert (cam.width, cam.height) == (row["width"], row["height"])
                        assert cam.instance_png is not None
                        n_cams += 1
                with np.load(os.path.join(root, "gts", info.scene_name, kf.sample_token, "labels.npz")) as npz:
                    for key in ("semantics", "mask_lidar", "mask_camera"):
                        np.testing.assert_array_equal(getattr(kf.occ, key), npz[key])
    assert n_cams == 2 * 4 * 6


def test_geometry_agrees_across_the_chain(tiny_mcap_dir):
    """Agreement fractions on the tiny world (figures in docs/ingest.md); a wrong extrinsic falls far below."""
    good = measure(str(tiny_mcap_dir))
    print("\ningest geometry agreement:", good.summary())
    assert good.total("points") > 10_000 and good.total("voxels_centre") > 5_000
    assert good.fraction("points") >= 0.90
    assert good.fraction("points_things") >= 0.90
    assert good.fraction("voxels_centre") >= 0.80
    assert good.fraction("voxels_footprint") >= 0.93
    assert good.fraction("voxels_things_footprint") >= 0.85
    wrong = measure(str(tiny_mcap_dir), swap_cameras=True)
    print("with swapped camera extrinsics:", wrong.summary())
    assert wrong.fraction("points") < 0.4 and wrong.fraction("voxels_footprint") < 0.4


def test_ingest_is_deterministic(tiny_dataroot, tiny_mcap_dir, tmp_path):
    Ingest(IngestConfig(dataroot=str(tiny_dataroot), version=VERSION, out_dir=str(tmp_path), occ3d_dir=str(tiny_dataroot / "gts"))).run()
    names = sorted(p for p in os.listdir(tiny_mcap_dir) if p.endswith(".mcap"))
    assert names
    for name in names:
        assert (tmp_path / name).read_bytes() == (tiny_mcap_dir / name).read_bytes()
