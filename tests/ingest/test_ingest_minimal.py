"""ingest -> reader on the hand-built minimal dataroot: every value read back equals the tables / files."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from minimal_dataroot import load_table

from langocc.errors import DataError, SchemaMismatchError
from langocc.geometry import make_transform
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.ingest import Ingest, IngestConfig, read_manifest
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.records import CAMERA_NAMES


def _ingest(d, out, **kw):
    cfg = IngestConfig(dataroot=d.root, version=d.version, out_dir=str(out), occ3d_dir=kw.pop("occ3d", d.occ3d_dir), **kw)
    return Ingest(cfg).run()


@pytest.fixture(scope="module")
def ingested(minimal_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap")
    report = _ingest(minimal_root, out)
    return minimal_root, out, report


def _tables(d):
    return {name: {r["token"]: r for r in load_table(d.root, name)} for name in ("sample_data", "ego_pose", "calibrated_sensor", "sample", "lidarseg")}


def test_round_trip_equals_tables_and_files(ingested):
    d, out, report = ingested
    assert report.written == d.scene_names
    t = _tables(d)
    paths = list_scenes(str(out))
    assert [os.path.basename(p) for p in paths] == [f"{n}.mcap" for n in d.scene_names]
    n_checked = 0
    for path, name in zip(paths, d.scene_names):
        with open_scene(path) as scene:
            assert scene.info.scene_name == name
            assert scene.info.split == ("val" if name == d.scene_names[-1] else "train")
            assert scene.info.dataroot_version == d.version
            assert {r["scene"] for r in scene.info.instances} == {name}
            kfs = list(scene.keyframes())
            assert [kf.index for kf in kfs] == list(range(scene.info.n_keyframes)) == [0, 1, 2]
            assert all(a.timestamp_us < b.timestamp_us for a, b in zip(kfs, kfs[1:]))
            for kf in kfs:
                assert kf.timestamp_us == t["sample"][kf.sample_token]["timestamp"]
                assert list(kf.cameras) == list(CAMERA_NAMES)
                for cam in kf.cameras.values():
                    sd = t["sample_data"][cam.sample_data_token]
                    assert sd["is_key_frame"] and sd["sample_token"] == kf.sample_token and cam.timestamp_us == sd["timestamp"]
                    ep, cs = t["ego_pose"][sd["ego_pose_token"]], t["calibrated_sensor"][sd["calibrated_sensor_token"]]
                    np.testing.assert_allclose(cam.T_world_ego, make_transform(ep["translation"], ep["rotation"]), atol=1e-12)
                    np.testing.assert_allclose(cam.T_ego_cam, make_transform(cs["translation"], cs["rotation"]), atol=1e-12)
                    np.testing.assert_allclose(cam.K, np.array(cs["camera_intrinsic"]), atol=1e-12)
                    assert (cam.width, cam.height) == (sd["width"], sd["height"])
                    with open(os.path.join(d.root, sd["filename"]), "rb") as f:
                        assert cam.jpeg == f.read()
                    stem = os.path.basename(sd["filename"]).split(".")[0]
                    with open(os.path.join(d.root, "synthetic/instances", cam.name, stem + ".png"), "rb") as f:
                        assert cam.instance_png == f.read()
                    n_checked += 1
                lid = kf.lidar
                sd = t["sample_data"][lid.sample_data_token]
                ep, cs = t["ego_pose"][sd["ego_pose_token"]], t["calibrated_sensor"][sd["calibrated_sensor_token"]]
                np.testing.assert_allclose(lid.T_world_ego, make_transform(ep["translation"], ep["rotation"]), atol=1e-12)
                np.testing.assert_allclose(lid.T_ego_lidar, make_transform(cs["translation"], cs["rotation"]), atol=1e-12)
                pts = np.fromfile(os.path.join(d.root, sd["filename"]), dtype=np.float32).reshape(-1, 5)
                np.testing.assert_array_equal(lid.points, pts)
                seg_row = next(r for r in t["lidarseg"].values() if r["sample_data_token"] == sd["token"])
                np.testing.assert_array_equal(lid.lidarseg, np.fromfile(os.path.join(d.root, seg_row["filename"]), dtype=np.uint8))
                stem = os.path.basename(sd["filename"]).split(".")[0]
                inst = np.fromfile(os.path.join(d.root, "synthetic/instances/LIDAR_TOP", stem + ".bin"), dtype=np.uint16)
                np.testing.assert_array_equal(lid.instance_ids, inst)
                with np.load(os.path.join(d.occ3d_dir, name, kf.sample_token, "labels.npz")) as npz:
                    for key in ("semantics", "mask_lidar", "mask_camera"):
                        np.testing.assert_array_equal(getattr(kf.occ, key), npz[key])
    assert n_checked == len(d.scene_names) * 3 * 6


def test_every_message_decodes_with_its_embedded_schema(ingested):
    """What Foxglove does: decode each protobuf message from the schema stored in the file itself."""
    _, out, _ = ingested
    topics = set()
    with open(os.path.join(out, "scene-0000.mcap"), "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "protobuf", channel.topic
            topics.add((channel.topic, schema.name))
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/CAM_FRONT/image", "/occupancy/gt", "/LIDAR_TOP"]):
            assert decoded.frame_id in ("CAM_FRONT", "base_link", "LIDAR_TOP")
            if channel.topic == "/LIDAR_TOP":  # keyframe sweeps carry their labels as extra fields
                assert [f.name for f in decoded.fields] == ["x", "y", "z", "intensity", "ring", "lidarseg", "instance"]
                assert decoded.point_stride == 24
    assert ("/CAM_FRONT/image", "foxglove.CompressedImage") in topics
    assert ("/CAM_BACK/camera_info", "foxglove.CameraCalibration") in topics
    assert ("/tf", "foxglove.FrameTransforms") in topics
    assert ("/LIDAR_TOP", "foxglove.PointCloud") in topics
    assert ("/occupancy/gt", "foxglove.VoxelGrid") in topics
    assert ("/synthetic/CAM_FRONT/instance", "foxglove.CompressedImage") in topics
    assert ("/sample", "langocc.Sample") in topics


def test_sweeps_only_with_flag(minimal_root, tmp_path):
    def n_front_images(out):
        with open(os.path.join(out, "scene-0000.mcap"), "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages(topics=["/CAM_FRONT/image"]))

    _ingest(minimal_root, tmp_path / "a", scenes=["scene-0000"], occ3d=None)
    _ingest(minimal_root, tmp_path / "b", scenes=["scene-0000"], occ3d=None, sweeps=True)
    assert n_front_images(tmp_path / "a") == 3
    assert n_front_images(tmp_path / "b") == 3 + 2  # one sweep between consecutive keyframes
    with open_scene(str(tmp_path / "b" / "scene-0000.mcap")) as scene:  # the reader still yields keyframes only
        kfs = list(scene.keyframes())
        assert len(kfs) == 3 and kfs[0].occ is None


@pytest.mark.parametrize("read_threads", [0, 1, 3])
def test_deterministic_bytes(minimal_root, ingested, tmp_path, read_threads):
    """Same input, same bytes, whether inputs are read on the writer's thread or by 1 or 3 reader threads."""
    _, out, _ = ingested
    _ingest(minimal_root, tmp_path, read_threads=read_threads)
    for name in minimal_root.scene_names:
        with open(os.path.join(out, f"{name}.mcap"), "rb") as a, open(tmp_path / f"{name}.mcap", "rb") as b:
            assert a.read() == b.read()


def test_rerun_skips_finished_and_redoes_changed(minimal_copy, tmp_path):
    d = minimal_copy
    first = _ingest(d, tmp_path, hash_inputs=True)
    assert first.written == d.scene_names
    again = _ingest(d, tmp_path, hash_inputs=True)
    assert again.skipped == d.scene_names and not again.written
    sd = next(r for r in load_table(d.root, "sample_data") if r["sample_token"] == "sample-1-0" and r["filename"].endswith(".jpg"))
    path = os.path.join(d.root, sd["filename"])
    data = open(path, "rb").read()
    with open(path, "wb") as f:  # same size, other content, newer mtime
        f.write(data[:-3] + bytes([data[-3] ^ 1]) + data[-2:])
    third = _ingest(d, tmp_path, hash_inputs=True)
    assert third.skipped == ["scene-0000"] and third.written == ["scene-0001"]
    manifest = read_manifest(str(tmp_path))
    assert list(manifest["scenes"]) == d.scene_names
    e = manifest["scenes"]["scene-0001"]
    assert e["n_keyframes"] == 3 and e["bytes"] == os.path.getsize(tmp_path / "scene-0001.mcap")
    assert e["input_sha256"] != first.results[1].entry["input_sha256"]
    import xxhash

    assert e["xxh3_128"] == xxhash.xxh3_128((tmp_path / "scene-0001.mcap").read_bytes()).hexdigest()


def test_input_content_hash_is_opt_in(minimal_copy, tmp_path):
    d = minimal_copy
    first = _ingest(d, tmp_path, occ3d=None)
    assert all("input_sha256" not in r.entry and r.entry["xxh3_128"] for r in first.results)
    assert _ingest(d, tmp_path, occ3d=None).skipped == d.scene_names
    hashed = _ingest(d, tmp_path, occ3d=None, hash_inputs=True)  # asked for now: the entries lack it, so rewrite
    assert hashed.written == d.scene_names and all(len(r.entry["input_sha256"]) == 64 for r in hashed.results)
    for a, b in zip(first.results, hashed.results):
        assert a.entry["xxh3_128"] == b.entry["xxh3_128"]  # same MCAP bytes either way


def test_shards_partition_scenes_and_share_one_manifest(minimal_root, tmp_path):
    names = minimal_root.scene_names
    written = []
    for i in range(3):
        written += _ingest(minimal_root, tmp_path, num_shards=3, shard_index=i, occ3d=None).written
    assert sorted(written) == sorted(names)
    assert {shard_of(n, 3) for n in names} <= {0, 1, 2}
    assert [os.path.basename(p) for p in list_scenes(str(tmp_path))] == [f"{n}.mcap" for n in names]
    for i in range(3):  # each shard records its options, also one that got no scene
        assert json.loads((tmp_path / f"ingest_config.shard{i}.json").read_text())["shard_index"] == i


def test_the_run_records_its_options(ingested, minimal_root, tmp_path):
    _, out, _ = ingested
    recorded = json.loads((out / "ingest_config.shard0.json").read_text())
    cfg = IngestConfig(dataroot=minimal_root.root, version=minimal_root.version, out_dir=str(out), occ3d_dir=minimal_root.occ3d_dir)
    assert recorded == json.loads(json.dumps(vars(cfg)))
    seen = []
    Ingest(IngestConfig(dataroot=minimal_root.root, version=minimal_root.version, out_dir=str(tmp_path), occ3d_dir=None, workers=2)).run(
        on_scene=lambda r: seen.append((r.scene_name, (tmp_path / "ingest_config.shard0.json").is_file())))
    assert sorted(seen) == [(n, True) for n in minimal_root.scene_names]  # written before the first callback


def test_reader_errors(ingested, tmp_path):
    with pytest.raises(DataError, match="manifest.json"):
        list_scenes(str(tmp_path))
    _, out, _ = ingested
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["schema"] = "mcap_topics.v0"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SchemaMismatchError):
        list_scenes(str(tmp_path))
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    with pytest.raises(DataError, match="junk.mcap"):
        open_scene(str(tmp_path / "junk.mcap"))


def test_parallel_workers_write_the_same_bytes(minimal_root, ingested, tmp_path):
    _, out, _ = ingested
    report = _ingest(minimal_root, tmp_path, workers=2)
    assert [r.scene_name for r in report.results] == minimal_root.scene_names
    for name in minimal_root.scene_names:
        assert (tmp_path / f"{name}.mcap").read_bytes() == (out / f"{name}.mcap").read_bytes()
    assert list(read_manifest(str(tmp_path))["scenes"]) == minimal_root.scene_names


def test_temp_file_of_a_killed_run_is_removed(minimal_root, tmp_path):
    import subprocess

    proc = subprocess.Popen(["true"])
    proc.wait()  # its pid is no longer alive
    stale = tmp_path / f"scene-0000.mcap.tmp-{proc.pid}"
    stale.write_bytes(b"half a file")
    _ingest(minimal_root, tmp_path, scenes=["scene-0000"], occ3d=None)
    assert not stale.exists() and (tmp_path / "scene-0000.mcap").is_file()
