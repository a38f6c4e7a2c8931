"""The MCAP writer's wire format: spliced protobuf payloads equal SerializeToString, the Occ3D cell order, and a
file that the mcap package's streaming reader (CRC-validating) and indexed reader both accept."""
from __future__ import annotations

import io

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from langocc.pipeline import mcap_writer as mw


class _Keep(io.BytesIO):
    def close(self) -> None:  # keep the bytes readable after the writer is done
        pass


def _write(compression: str) -> bytes:
    out = _Keep()
    w = mw.SceneMcapWriter(out, compression=compression, chunk_size=4096)
    rng = np.random.default_rng(0)
    w.add_metadata("scene", {"schema": "mcap_topics.v1"})
    w.write_tf(10, [("world", "base_link", [1, 2, 3], [1, 0, 0, 0])])
    w.register("occupancy")
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}
    w.write_chunk(w.occupancy_chunk(10, arrays))
    for t in range(20, 30):
        w.write_camera_image("CAM_FRONT", t, b"\xff\xd8" + bytes(rng.integers(0, 255, 3000, dtype=np.uint8)) + b"\xff\xd9")
    w.write_lidar(25, mw.pack_lidar(rng.normal(size=(7, 5)).astype(np.float32).tobytes(), {"lidarseg": np.arange(7, dtype=np.uint8)}))
    w.write_sample(30, {"index": 0})
    w.finish()
    assert w.n_messages == 14 and w.n_bytes == len(out.getvalue())
    return out.getvalue()


def test_spliced_payload_fields_equal_protobuf_serialisation():
    data = bytes(range(256)) * 3
    head, tail = CompressedImage(timestamp=mw.stamp(1_500_001)), CompressedImage(format="jpeg", frame_id="CAM_FRONT")
    full = CompressedImage(timestamp=mw.stamp(1_500_001), data=data, format="jpeg", frame_id="CAM_FRONT")
    assert b"".join(mw.bytes_field_pieces(head, 2, memoryview(data), tail)) == full.SerializeToString()
    assert b"".join(mw.bytes_field_pieces(head, 2, b"", tail)) == CompressedImage(timestamp=mw.stamp(1_500_001), format="jpeg", frame_id="CAM_FRONT").SerializeToString()
    pc = PointCloud(frame_id="LIDAR_TOP", point_stride=20)
    assert b"".join(mw.bytes_field_pieces(pc, 6, data)) == PointCloud(frame_id="LIDAR_TOP", point_stride=20, data=data).SerializeToString()
    big = bytes(300_000)  # multi-byte length varint
    vg = VoxelGrid(row_count=200, column_count=200)
    assert b"".join(mw.bytes_field_pieces(vg, 11, big)) == VoxelGrid(row_count=200, column_count=200, data=big).SerializeToString()


def test_occupancy_payload_cell_order():
    rng = np.random.default_rng(1)
    arrays = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in ("semantics", "mask_lidar", "mask_camera")}
    data = np.frombuffer(mw.occupancy_payload(arrays), np.uint8)
    X, Y, Z = 200, 200, 16
    for x, y, z in [(0, 0, 0), (199, 0, 3), (5, 177, 15), (123, 45, 7)]:
        for f, k in enumerate(("semantics", "mask_lidar", "mask_camera")):
            assert data[((z * Y + y) * X + x) * 3 + f] == arrays[k][x, y, z]
    other = {k: rng.integers(0, 18, (200, 200, 16), dtype=np.uint8) for k in arrays}
    stacked = [np.stack([a[k] for k in ("semantics", "mask_lidar", "mask_camera")], -1).transpose(2, 1, 0, 3).tobytes() for a in (arrays, other)]
    assert bytes(mw.occupancy_payload(arrays, reuse=True)) == stacked[0] == data.tobytes()
    assert bytes(mw.occupancy_payload(other, reuse=True)) == stacked[1]  # the thread's scratch buffers, reused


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
        assert len(grid.data) == 200 * 200 * 16 * 3 and grid.cell_stride == 3
        summary = reader.get_summary()
        assert summary.statistics.message_count == 14 and len(summary.metadata_indexes) == 1
        assert {c.compression for c in summary.chunk_indexes} == ({"", compression} if compression != "none" else {""})
