"""The MCAP writer's wire format: spliced protobuf payloads equal SerializeToString, the Occ3D cell order, and a
file that the mcap package's streaming reader (CRC-validating) and indexed reader both accept."""
from __future__ import annotations

import io

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from langocc.pipeline import mcap_writer as mw
from langocc.pipeline import mcap_writer_payloads as payloads
from langocc.pipeline.mcap_reader import occupancy_arrays
from langocc.schemas import load_schema


class _Keep(io.BytesIO):
    def close(self) -> None:  # keep the bytes readable after the writer is done
        pass


def _write(compression: str) -> bytes:
    out = _Keep()
    w = mw.SceneMcapWriter(out, compression=compression, chunk_size=4096)
    rng = np.random.default_rng(0)
    w.add_metadata("scene", {"schema": "mcap_topics.v2"})
    w.write_tf(10, [("world", "base_link", [1, 2, 3], [1, 0, 0, 0])])
    w.register("occupancy")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}
    w.write_chunk(w.occupancy_chunk(10, arrays))
    for t in range(20, 30):
        w.write_camera_image("CAM_FRONT", t, b"\xff\xd8" + bytes(rng.integers(0, 255, 3000, dtype=np.uint8)) + b"\xff\xd9")
    w.write_lidar(25, payloads.pack_lidar(rng.normal(size=(7, 5)).astype(np.float32).tobytes(), {"lidarseg": np.arange(7, dtype=np.uint8)}))
    w.write_sample(30, {"index": 0})
    w.finish()
    assert w.n_messages == 14 and w.n_bytes == len(out.getvalue())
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
    """Layout v2: data[(((X - 1 - x) * Y + y) * Z + z) * 3 + f] = field_f[x, y, z]; the reader inverts it (and v1)."""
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
    back = occupancy_arrays(data.tobytes(), load_schema("mcap_topics.v2")["topics"]["occupancy"])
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
        kinds = [type(r).__name__ for r in StreamReader(io.BytesIO(blob), validate_crcs=True).records]
        assert kinds[0] == "Header" and kinds[-1] == "Footer" and kinds.count("Message") == 14
        reader = make_reader(io.BytesIO(blob))
        msgs = list(reader.iter_messages(log_time_order=True))
        assert [m.log_time for _, _, m in msgs] == sorted(m.log_time for _, _, m in msgs) and len(msgs) == 14
        grid = VoxelGrid.FromString(next(m.data for _, c, m in msgs if c.topic == "/occupancy/gt"))
        assert len(grid.data) == 200 * 200 * 16 * 3 and grid.cell_stride == 3 and (grid.column_count, grid.row_count) == (16, 200)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 14 and len(summary.metadata_indexes) == 1
        assert {c.compression for c in summary.chunk_indexes} == ({"", compression} if compression != "none" else {""})


def test_occupancy_chunks_keep_their_own_grid_with_every_compression():
    """Grid chunks are built in per-thread scratch buffers: each written grid must still read back as its own."""
    rng = np.random.default_rng(3)
    names = ("semantics", "mask_lidar", "mask_camera")
    grids = [{k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in names} for _ in range(3)]
    spec = load_schema("mcap_topics.v2")["topics"]["occupancy"]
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
    import pytest

    from langocc.errors import SchemaMismatchError
    from langocc.pipeline.mcap_reader import READABLE_LAYOUTS, _decode_occupancy

    assert READABLE_LAYOUTS == ("mcap_topics.v1", "mcap_topics.v2")
    rng = np.random.default_rng(4)
    names = ("semantics", "mask_lidar", "mask_camera")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in names}
    fields = [PackedElementField(name=k, offset=i, type=PackedElementField.UINT8) for i, k in enumerate(names)]
    v1 = VoxelGrid(column_count=200, row_count=200, cell_stride=3, row_stride=600, slice_stride=120000, fields=fields,
                   data=np.stack([arrays[k] for k in names], -1).transpose(2, 1, 0, 3).tobytes())
    occ = _decode_occupancy(v1, load_schema("mcap_topics.v1")["topics"]["occupancy"])
    assert all(np.array_equal(getattr(occ, k), arrays[k]) for k in names)
    with pytest.raises(SchemaMismatchError):
        _decode_occupancy(v1, load_schema("mcap_topics.v2")["topics"]["occupancy"])
