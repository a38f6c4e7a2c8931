"""The MCAP writer's wire format: spliced protobuf payloads equal SerializeToString, the Occ3D cell order, and a
file with every CRC that the mcap package's streaming and indexed readers accept (CRC-validating) and decode with
only the protobuf decoder."""
from __future__ import annotations

import io
import zlib

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from langocc.pipeline import mcap_writer as mw
from langocc.pipeline import mcap_writer_boxes as boxes
from langocc.pipeline import mcap_writer_payloads as payloads
from langocc.pipeline.mcap_integrity import metadata_crc32
from langocc.pipeline.mcap_reader import occupancy_arrays
from langocc.schemas import load_schema


class _Keep(io.BytesIO):
    def close(self) -> None:  # keep the bytes readable after the writer is done
        pass


ENTRY = {"scene_token": "s", "scene_name": "synth-0001", "sample_token": "k0", "index": 0, "timestamp_us": 30,
         "occ_timestamp_us": 25, "split": "val", "has_occ": True,
         "sensors": {"LIDAR_TOP": {"sample_data_token": "l0", "timestamp_us": 25, "filename": "samples/x.pcd.bin",
                                   "width": 0, "height": 0, "has_instance": False, "has_lidarseg": True}}}
BOX = {"token": "a0", "instance_token": "i0", "category": "vehicle.car", "translation": [1.0, 2.0, 0.8],
       "size": [1.9, 4.5, 1.6], "rotation": [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]}


def _write(compression: str) -> bytes:
    out = _Keep()
    w = mw.SceneMcapWriter(out, compression=compression, chunk_size=4096)
    rng = np.random.default_rng(0)
    w.add_metadata("scene", {"schema": "mcap_topics.v3"})
    w.write_tf(10, [("world", "base_link", [1, 2, 3], [1, 0, 0, 0])])
    w.register("occupancy")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}
    w.write_chunk(w.occupancy_chunk(10, arrays))
    for t in range(20, 30):
        w.write_camera_image("CAM_FRONT", t, b"\xff\xd8" + bytes(rng.integers(0, 255, 3000, dtype=np.uint8)) + b"\xff\xd9")
    w.write_lidar(25, payloads.pack_lidar(rng.normal(size=(7, 5)).astype(np.float32).tobytes(), {"lidarseg": np.arange(7, dtype=np.uint8)}))
    w.write_boxes(30, [BOX])
    w.write_sample(30, ENTRY)
    w.finish()
    assert w.n_messages == 15 and w.n_bytes == len(out.getvalue())
    return out.getvalue()


def test_spliced_payload_fields_equal_protobuf_serialisation():
    data = bytes(range(256)) * 3
    head, tail = CompressedImage(timestamp=payloads.stamp(1_500_001)), CompressedImage(format="jpeg", frame_id="CAM_FRONT")
    full = CompressedImage(timestamp=payloads.stamp(1_500_001), data=data, format="jpeg", frame_id="CAM_FRONT")
    assert b"".join(payloads.bytes_field_pieces(head, 2, memoryview(data), tail)) == full.SerializeToString()
    assert b"".join(payloads.bytes_field_pieces(head, 2, b"", tail)) == CompressedImage(timestamp=payloads.stamp(1_500_001), format="jpeg", frame_id="CAM_FRONT").SerializeToString()
    pc = PointCloud(frame_id="LIDAR_TOP", point_stride=20)
    assert b"".join(payloads.bytes_field_pieces(pc, 6, data)) == PointCloud(frame_id="LIDAR_TOP", point_stride=20, data=data).SerializeToString()
    big = bytes(300_000)  # multi-byte length varint
    vg = VoxelGrid(row_count=200, column_count=200)
    assert b"".join(payloads.bytes_field_pieces(vg, 11, big)) == VoxelGrid(row_count=200, column_count=200, data=big).SerializeToString()


def test_occupancy_payload_cell_order():
    """Layouts v2 / v3: data[(((X - 1 - x) * Y + y) * Z + z) * 3 + f] = field_f[x, y, z]; the reader inverts it (and v1)."""
    rng = np.random.default_rng(1)
    names = ("semantics", "mask_lidar", "mask_camera")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in names}
    data = np.frombuffer(payloads.occupancy_payload(arrays), np.uint8)
    X, Y, Z = 200, 200, 16
    for x, y, z in [(0, 0, 0), (199, 0, 3), (5, 177, 15), (123, 45, 7)]:
        for f, k in enumerate(names):
            assert data[(((X - 1 - x) * Y + y) * Z + z) * 3 + f] == arrays[k][x, y, z]
    other = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in arrays}
    stacked = [np.stack([a[k] for k in names], -1)[::-1].tobytes() for a in (arrays, other)]
    assert bytes(payloads.occupancy_payload(arrays, reuse=True)) == stacked[0] == data.tobytes()
    assert bytes(payloads.occupancy_payload(other, reuse=True)) == stacked[1]  # the thread's scratch buffers, reused
    assert load_schema("mcap_topics.v3")["topics"]["occupancy"] == load_schema("mcap_topics.v2")["topics"]["occupancy"]
    back = occupancy_arrays(data.tobytes(), load_schema("mcap_topics.v3")["topics"]["occupancy"])
    assert all(np.array_equal(back[k], arrays[k]) for k in names)
    v1_data = np.stack([arrays[k] for k in names], -1).transpose(2, 1, 0, 3).tobytes()  # files written before v2
    back = occupancy_arrays(v1_data, load_schema("mcap_topics.v1")["topics"]["occupancy"])
    assert all(np.array_equal(back[k], arrays[k]) for k in names)


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_voxel_grid_places_cells_where_occ3d_has_them():
    """Foxglove's reading of the VoxelGrid (cell i at slice / row / column from the strides, corner at pose applied
    to (column, row, slice) * cell_size) puts Occ3D cell [x, y, z] at ego [-40, -40, -1] + 0.4 * [x, y, z] m."""
    X, Y, Z = 200, 200, 16
    idx = np.arange(X * Y * Z)
    arrays = {"semantics": (idx % 251).astype(np.uint8).reshape(X, Y, Z), "mask_lidar": (idx // 251 % 251).astype(np.uint8).reshape(X, Y, Z),
              "mask_camera": (idx // 63001).astype(np.uint8).reshape(X, Y, Z)}  # the three fields identify a cell
    w = mw.SceneMcapWriter(_Keep(), compression="none")
    grid = VoxelGrid.FromString(b"".join(bytes(p) for p in w._voxel_grid_pieces(5, payloads.occupancy_payload(arrays))))
    assert grid.frame_id == "base_link" and grid.timestamp.nanos == 5000 and len(grid.data) == X * Y * Z * grid.cell_stride
    assert (grid.row_stride, grid.slice_stride) == (grid.column_count * grid.cell_stride, grid.row_count * grid.column_count * grid.cell_stride)
    R, t = _quat_matrix(grid.pose.orientation), np.array([grid.pose.position.x, grid.pose.position.y, grid.pose.position.z])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    cells = np.frombuffer(grid.data, np.uint8).reshape(-1, grid.cell_stride)
    rng = np.random.default_rng(2)
    for i in rng.integers(0, X * Y * Z, 500).tolist() + [0, X * Y * Z - 1]:
        byte = i * grid.cell_stride
        s_, r_, c_ = byte // grid.slice_stride, byte % grid.slice_stride // grid.row_stride, byte % grid.row_stride // grid.cell_stride
        centre = R @ ((np.array([c_, r_, s_]) + 0.5) * grid.cell_size.x) + t
        v = cells[i].astype(np.int64)
        flat = int(v[2]) * 63001 + int(v[1]) * 251 + int(v[0])  # the Occ3D flat index this cell came from
        x, y, z = np.unravel_index(flat, (X, Y, Z))
        np.testing.assert_allclose(centre, np.array([-40, -40, -1]) + (np.array([x, y, z]) + 0.5) * 0.4, atol=1e-9)


def test_cached_message_parts_equal_protobuf_serialisation():
    """camera_info, tf, PointCloud and VoxelGrid heads are built from cached parts; each equals SerializeToString."""
    out = _Keep()
    w = mw.SceneMcapWriter(out, compression="none")
    K = [[800.5, 0, 400.25], [0, 801.0, 225.0], [0, 0, 1]]
    for t_us in (1_500_000_000_123_456, 1_500_000_000_000_000, 7):
        w.write_camera_info("CAM_FRONT", t_us, K, 800, 450)
        w.write_tf(t_us, [("world", "base_link", [1.5, -2.0, 0.0], [0.9, 0.1, 0.0, -0.1]), ("base_link", "CAM_FRONT", [1.0, 0.0, 1.6], [0.5, -0.5, 0.5, -0.5])])
        w.write_lidar(t_us, payloads.pack_lidar(np.arange(35, dtype=np.float32).tobytes(), {"lidarseg": np.arange(7, dtype=np.uint8), "instance": np.arange(7, dtype=np.uint16) * 300}))
    w.finish()
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    msgs = [(c.topic, m) for _, c, m in make_reader(io.BytesIO(out.getvalue())).iter_messages(log_time_order=False)]
    assert len(msgs) == 9
    for topic, m in msgs:
        cls = {"/CAM_FRONT/camera_info": CameraCalibration, "/tf": FrameTransforms, "/LIDAR_TOP": PointCloud}[topic]
        decoded = cls.FromString(m.data)
        assert decoded.SerializeToString() == m.data, topic  # canonical serialisation, byte for byte
        assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == m.log_time if topic != "/tf" else \
            all(tf.timestamp.seconds * 10**9 + tf.timestamp.nanos == m.log_time for tf in decoded.transforms)
    info = CameraCalibration.FromString(next(m.data for tp, m in msgs if tp == "/CAM_FRONT/camera_info"))
    assert list(info.K) == [800.5, 0, 400.25, 0, 801.0, 225.0, 0, 0, 1] and info.width == 800 and info.frame_id == "CAM_FRONT"
    tf = FrameTransforms.FromString(next(m.data for tp, m in msgs if tp == "/tf"))
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [("world", "base_link"), ("base_link", "CAM_FRONT")]
    assert (tf.transforms[0].rotation.w, tf.transforms[0].rotation.x, tf.transforms[0].translation.y) == (0.9, 0.1, -2.0)


def test_file_is_valid_mcap_and_deterministic():
    for compression in ("lz4", "zstd", "none"):
        blob = _write(compression)
        assert blob == _write(compression)
        records = list(StreamReader(io.BytesIO(blob), validate_crcs=True).records)  # chunk CRCs checked
        kinds = [type(r).__name__ for r in records]
        assert kinds[0] == "Header" and kinds[-1] == "Footer" and kinds.count("Message") == 15
        footer = records[-1]
        assert footer.summary_crc == zlib.crc32(blob[footer.summary_start:-8 - 4]) != 0
        reader = make_reader(io.BytesIO(blob), validate_crcs=True, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages(log_time_order=True))  # every topic has a protobuf decoder
        assert [m.log_time for _, _, m, _ in msgs] == sorted(m.log_time for _, _, m, _ in msgs) and len(msgs) == 15
        grid = next(d for _, c, _, d in msgs if c.topic == "/occupancy/gt")
        assert len(grid.data) == 200 * 200 * 16 * 3 and grid.cell_stride == 3 and (grid.column_count, grid.row_count) == (16, 200)
        sample = next(d for _, c, _, d in msgs if c.topic == "/sample")
        assert (sample.sample_token, sample.index, sample.has_occ, sample.occ_timestamp_us) == ("k0", 0, True, 25)
        assert [(s.channel, s.filename, s.has_lidarseg) for s in sample.sensors] == [("LIDAR_TOP", "samples/x.pcd.bin", True)]
        summary = reader.get_summary()
        assert summary.statistics.message_count == 15 and len(summary.metadata_indexes) == 1
        assert {c.compression for c in summary.chunk_indexes} == ({"", compression} if compression != "none" else {""})
        meta = next(reader.iter_metadata()).metadata
        assert meta["crc32"] == str(metadata_crc32(meta)) and meta["schema"] == "mcap_topics.v3"


def test_chunk_crcs_are_written_and_checked():
    """Every chunk's uncompressed CRC is zlib.crc32 of its records; a changed byte inside one fails validation."""
    blob = _write("lz4")
    chunks = [r for r in StreamReader(io.BytesIO(blob), emit_chunks=True).records if type(r).__name__ == "Chunk"]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    summary = make_reader(io.BytesIO(blob)).get_summary()
    raw = next(ci for ci in summary.chunk_indexes if ci.compression == "")
    bad = bytearray(blob)
    bad[raw.chunk_start_offset + raw.chunk_length - 10] ^= 0x55  # inside the last message of an uncompressed chunk
    with pytest.raises(ValueError, match="crc validation failed"):
        list(make_reader(io.BytesIO(bytes(bad)), validate_crcs=True).iter_messages())


def test_boxes_scene_update():
    """A box becomes a cube at its pose with size (l, w, h), coloured by its Occ3D class, labelled, tracked by
    instance; each update first deletes the earlier entities."""
    upd = SceneUpdate.FromString(next(
        m.data for _, c, m in make_reader(io.BytesIO(_write("none"))).iter_messages() if c.topic == "/markers/annotations"))
    assert [d.type for d in upd.deletions] == [SceneEntityDeletion.ALL] and len(upd.entities) == 1
    e = upd.entities[0]
    assert (e.id, e.frame_id, e.timestamp.nanos) == ("i0", "world", 30_000)
    cube = e.cubes[0]
    assert (cube.size.x, cube.size.y, cube.size.z) == (4.5, 1.9, 1.6)
    assert (cube.pose.position.x, cube.pose.position.y, cube.pose.position.z) == (1.0, 2.0, 0.8)
    q = cube.pose.orientation
    assert (q.w, q.x, q.y, q.z) == tuple(BOX["rotation"])
    assert (round(cube.color.r * 255), round(cube.color.g * 255), round(cube.color.b * 255)) == (0, 150, 245)  # Occ3D car
    assert e.texts[0].text == "vehicle.car" and e.texts[0].pose.position.z == 0.8 + 0.8
    assert {kv.key: kv.value for kv in e.metadata} == {"category": "vehicle.car", "instance_token": "i0", "sample_annotation_token": "a0"}
    assert boxes.category_rgb("animal") == boxes.OTHER_RGB and boxes.category_rgb("human.pedestrian.adult") == (255, 0, 0)


def _reference_update(t_us, rows, frame_id) -> SceneUpdate:
    """The SceneUpdate of the boxes built from the protobuf classes (what the spliced bytes must parse to)."""
    ts = payloads.stamp(t_us)
    entities = []
    for b in rows:
        (x, y, z), (w_, l_, h_), (qw, qx, qy, qz) = b["translation"], b["size"], b["rotation"]
        r, g, bl = (c / 255.0 for c in boxes.category_rgb(b["category"]))
        entities.append(SceneEntity(
            timestamp=ts, frame_id=frame_id, id=b["instance_token"], frame_locked=True,
            metadata=[KeyValuePair(key="category", value=b["category"]), KeyValuePair(key="instance_token", value=b["instance_token"]),
                      KeyValuePair(key="sample_annotation_token", value=b["token"])],
            cubes=[CubePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
                                 size=Vector3(x=l_, y=w_, z=h_), color=Color(r=r, g=g, b=bl, a=boxes.ALPHA))],
            texts=[TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z + h_ / 2), orientation=Quaternion(w=1.0)), billboard=True,
                                 font_size=boxes.FONT_SIZE, scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                 text=b["category"])]))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletion.ALL)], entities=entities)


def test_spliced_scene_update_equals_the_message_classes():
    rng = np.random.default_rng(5)
    rows = [{"token": f"a{i}" * 16, "instance_token": f"i{i}" * 16, "category": c, "translation": rng.normal(0, 50, 3).tolist(),
             "size": rng.uniform(0.3, 12, 3).tolist(), "rotation": (q / np.linalg.norm(q)).tolist()}
            for i, (c, q) in enumerate(zip(["vehicle.car", "animal", "movable_object.barrier", "vehicle.car"], rng.normal(size=(4, 4))))]
    rows.append({**BOX, "translation": [0.0, -0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]})  # zeros are written too
    for t_us, sel in ((1_533_151_604_094_061, rows), (7, []), (10**6, rows[:1])):
        assert SceneUpdate.FromString(boxes.scene_update_bytes(t_us, sel, "world")) == _reference_update(t_us, sel, "world")


def test_occupancy_chunks_keep_their_own_grid_with_every_compression():
    """Grid chunks are built in per-thread scratch buffers: each written grid must still read back as its own."""
    rng = np.random.default_rng(3)
    names = ("semantics", "mask_lidar", "mask_camera")
    grids = [{k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in names} for _ in range(3)]
    spec = load_schema("mcap_topics.v3")["topics"]["occupancy"]
    for compression in ("lz4", "zstd", "none"):
        out = _Keep()
        w = mw.SceneMcapWriter(out, compression=compression)
        w.register("occupancy")
        chunks = [w.occupancy_chunk(10 + i, g) for i, g in enumerate(grids)]  # all built before any is written
        for c in chunks:
            w.write_chunk(c)
        w.finish()
        msgs = list(make_reader(io.BytesIO(out.getvalue())).iter_messages(log_time_order=True))
        assert len(msgs) == 3
        for (_, _, m), g in zip(msgs, grids):
            back = occupancy_arrays(VoxelGrid.FromString(m.data).data, spec)
            assert all(np.array_equal(back[k], g[k]) for k in names), compression


def test_reader_decodes_v1_grids_and_rejects_mismatched_ones():
    """Files written before layout v2 (grid data [z, y, x], 200 columns) still decode; a grid whose shape does not
    match its file's layout is a SchemaMismatchError."""
    from langocc.errors import SchemaMismatchError
    from langocc.pipeline.mcap_reader import READABLE_LAYOUTS, _decode_occupancy

    assert READABLE_LAYOUTS == ("mcap_topics.v1", "mcap_topics.v2", "mcap_topics.v3")
    rng = np.random.default_rng(4)
    names = ("semantics", "mask_lidar", "mask_camera")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in names}
    fields = [PackedElementField(name=k, offset=i, type=PackedElementField.UINT8) for i, k in enumerate(names)]
    v1 = VoxelGrid(column_count=200, row_count=200, cell_stride=3, row_stride=600, slice_stride=120000, fields=fields,
                   data=np.stack([arrays[k] for k in names], -1).transpose(2, 1, 0, 3).tobytes())
    occ = _decode_occupancy(v1, load_schema("mcap_topics.v1")["topics"]["occupancy"])
    assert all(np.array_equal(getattr(occ, k), arrays[k]) for k in names)
    with pytest.raises(SchemaMismatchError):
        _decode_occupancy(v1, load_schema("mcap_topics.v3")["topics"]["occupancy"])
