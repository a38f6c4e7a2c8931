"""Write one scene's messages into an MCAP file with the Foxglove protobuf schemas (layout: mcap_topics.v3).

:class:`SceneMcapWriter` owns the topic names, frame ids, field layouts and message types, all taken from
``schemas/mcap_topics.v3.json`` (the reader loads the same file, and also reads v1 and v2 files). Inputs are nuScenes
values (metres, quaternions w, x, y, z, microseconds); log times are written as nanoseconds. Image and point
payloads are passed through without copies (:mod:`~langocc.pipeline.mcap_writer_payloads`), the MCAP records are
built by :class:`~langocc.pipeline.mcap_writer_records.McapFile` (the format's records, written as lists of
buffers) instead of the ``mcap`` package's writer, which copies every payload three times, and the output stream
is written and hashed on a worker thread as it is produced (:mod:`~langocc.pipeline.mcap_writer_sink`,
:attr:`SceneMcapWriter.xxh3_128`). Every message is protobuf (``/sample``: :mod:`~langocc.pipeline.mcap_sample_message`;
the boxes: :mod:`~langocc.pipeline.mcap_writer_boxes`), and every CRC of the format is written (the layout's
``crcs``).
"""
from __future__ import annotations

import functools
from typing import IO, Any, Optional, Sequence

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from mcap_protobuf.schema import build_file_descriptor_set

from langocc.pipeline.mcap_integrity import metadata_crc32
from langocc.pipeline.mcap_sample_message import sample_message
from langocc.pipeline.mcap_writer_boxes import scene_update_bytes
from langocc.pipeline.mcap_writer_payloads import (
    EMPTY,
    LAYOUT_NAME,
    NUMERIC,
    PackedPoints,
    bytes_field_pieces,
    layout,
    occupancy_payload,
    pack_lidar,
    scratch_record,
    timestamp_field,
    varint,
)
from langocc.pipeline.mcap_writer_records import BuiltChunk, ChunkBuilder, McapFile
from langocc.pipeline.mcap_writer_sink import BackgroundSink, Buffer, nbytes

__all__ = ["COMPRESSIONS", "LAYOUT_NAME", "LIBRARY", "PackedPoints", "SceneMcapWriter", "layout", "occupancy_payload",
           "pack_lidar"]

COMPRESSIONS = {"none": "", "lz4": "lz4", "zstd": "zstd"}
"""--compression name -> MCAP chunk compression string."""
LIBRARY = "langocc ingest (mcap_topics.v3)"  # fixed header string: same input -> same bytes


class SceneMcapWriter:
    """Explicit lifecycle: construct (writes the header), ``write_*``, ``finish()`` (writes the index), ``close()``.

    Chunks hold either 'packed' messages (compressed with ``compression``) or 'raw' ones (JPEG / PNG payloads and
    points, never compressed); a chunk is closed whenever the group changes, so callers write each window's packed
    messages, then its raw ones (see the layout's ``chunk_groups``). An Occ3D grid goes in a chunk of its own,
    which :meth:`occupancy_chunk` builds and compresses on the caller's (reader) thread. The format's CRCs are
    written (chunks, summary, attachments) and each metadata record gets a ``crc32`` key; the whole file's
    XXH3-128 hash (:attr:`xxh3_128`, computed on a worker thread as bytes are written) goes to the manifest.
    """

    def __init__(self, raw: IO[bytes], compression: str = "lz4", chunk_size: int = 1024 * 1024):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        self.layout = layout()
        self.topics = self.layout["topics"]
        self.frames = self.layout["frames"]
        self.stream = BackgroundSink(raw)
        self._compression = {"packed": COMPRESSIONS[compression], "raw": COMPRESSIONS[self.layout["chunk_groups"]["raw"]]}
        self._file = McapFile(self.stream, chunk_size=chunk_size, profile=self.layout["profile"], library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._tails: dict[tuple[str, str], Any] = {}
        self._tf_rest: dict[tuple, bytes] = {}
        self._info_rest: dict[tuple, bytes] = {}
        self._head_rest: dict[tuple, bytes] = {}
        self._finished = False

    # ------------------------------------------------------------ plumbing
    def _channel(self, topic: str, key: str, message_class: Optional[type] = None) -> int:
        if topic in self._channel_ids:
            return self._channel_ids[topic]
        spec = self.topics[key]
        assert spec["encoding"] == "protobuf", spec
        name = message_class.DESCRIPTOR.full_name
        assert name == spec["schema"], f"layout says {spec['schema']} for {key}, writer has {name}"
        if name not in self._schema_ids:
            fds = _descriptor_set(message_class)
            self._schema_ids[name] = self._file.register_schema(name=name, encoding="protobuf", data=fds)
        schema_id = self._schema_ids[name]
        cid = self._file.register_channel(topic=topic, message_encoding=spec["encoding"], schema_id=schema_id)
        self._channel_ids[topic] = cid
        return cid

    def _write(self, key: str, topic: str, t_us: int, message: Any) -> None:
        self._write_pieces(key, topic, t_us, type(message), [message.SerializeToString()])

    def _write_pieces(self, key: str, topic: str, t_us: int, message_class: Optional[type], pieces: list[Buffer]) -> None:
        cid = self._channel(topic, key, message_class)
        group = self.topics[key].get("chunk_group", "packed")
        self._file.add_message(cid, int(t_us) * 1000, pieces, self._compression[group])

    # ------------------------------------------------------------ messages
    def write_tf(self, t_us: int, transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]]) -> None:
        """One FrameTransforms at t: each entry (parent, child, translation xyz, rotation wxyz) is T_parent_child.

        Serialised by hand from cached parts: each FrameTransform is its timestamp field followed by its other
        fields (parent, child, translation, rotation; the same for every time of a calibrated sensor, so cached),
        each a length-delimited field 1 of FrameTransforms (= ``SerializeToString``, tested).
        """
        ts = timestamp_field(t_us)
        out = []
        for parent, child, t, q in transforms:
            key = (parent, child, tuple(t), tuple(q))
            rest = self._tf_rest.get(key)
            if rest is None:
                w, x, y, z = (float(v) for v in q)
                rest = FrameTransform(
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                    rotation=Quaternion(x=x, y=y, z=z, w=w),
                ).SerializeToString()
                if len(self._tf_rest) < 4096:
                    self._tf_rest[key] = rest
            out += [b"\x0a", varint(len(ts) + len(rest)), ts, rest]
        self._write_pieces("tf", self.topics["tf"]["topic"], t_us, FrameTransforms, [b"".join(out)])

    def write_camera_info(self, camera: str, t_us: int, K: Sequence[Sequence[float]], width: int, height: int) -> None:
        """camera_info at t: K, P = [K | 0], R = I, size, zero plumb_bob distortion (nuScenes images are undistorted).

        The fields after the timestamp are the same at every time of a calibrated camera: serialised once.
        """
        info_spec = self.topics["camera_info"]
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        key = (camera, K.tobytes(), int(width), int(height))
        rest = self._info_rest.get(key)
        if rest is None:
            P = np.hstack([K, np.zeros((3, 1))])
            rest = self._info_rest[key] = CameraCalibration(
                frame_id=info_spec["frame_id"].format(camera=camera),
                width=int(width),
                height=int(height),
                distortion_model=info_spec["distortion_model"],
                D=[0.0] * 5,
                K=K.ravel().tolist(),
                R=np.eye(3).ravel().tolist(),
                P=P.ravel().tolist(),
            ).SerializeToString()
        self._write_pieces("camera_info", info_spec["topic"].format(camera=camera), t_us, CameraCalibration, [timestamp_field(t_us) + rest])

    def write_camera_image(self, camera: str, t_us: int, jpeg: Buffer) -> None:
        """The JPEG bytes as a CompressedImage (passed through, not copied)."""
        self._write_image("camera_image", camera, t_us, jpeg)

    def write_instance_image(self, camera: str, t_us: int, png: Buffer) -> None:
        self._write_image("instance_image", camera, t_us, png)

    def _write_image(self, key: str, camera: str, t_us: int, data: Buffer) -> None:
        spec = self.topics[key]
        cached = self._tails.get((key, camera))
        if cached is None:  # CompressedImage fields: timestamp 1, data 2, format 3, frame_id 4
            tail = CompressedImage(format=spec["format"], frame_id=spec["frame_id"].format(camera=camera)).SerializeToString()
            cached = self._tails[(key, camera)] = (spec["topic"].format(camera=camera), tail)
        topic, tail = cached
        n = nbytes(data)
        pieces = [timestamp_field(t_us), varint(0x12) + varint(n), data, tail] if n else [timestamp_field(t_us), tail]
        self._write_pieces(key, topic, t_us, CompressedImage, pieces)

    def write_lidar(self, t_us: int, points: "PackedPoints") -> None:
        """A LIDAR_TOP PointCloud in the sensor frame (:func:`pack_lidar` builds ``points``; data, field 6, not copied)."""
        spec = self.topics["lidar"]
        key = ("lidar", points.stride, tuple(points.fields))
        rest = self._head_rest.get(key)
        if rest is None:  # PointCloud fields 2-5 (frame_id, pose, point_stride, fields): the same for every sweep
            fields = [PackedElementField(name=n, offset=o, type=NUMERIC[t][0]) for n, o, t in points.fields]
            rest = self._head_rest[key] = PointCloud(frame_id=spec["frame_id"], pose=_identity_pose(), point_stride=points.stride, fields=fields).SerializeToString()
        pieces = [timestamp_field(t_us) + rest] + bytes_field_pieces(EMPTY, 6, points.data)[1:]
        self._write_pieces("lidar", spec["topic"], t_us, PointCloud, pieces)

    def register(self, key: str) -> None:
        """Register a topic's channel now (call before building its chunks on other threads: ids stay deterministic)."""
        cls = {"occupancy": VoxelGrid}[key]
        self._channel(self.topics[key]["topic"], key, cls)

    def _voxel_grid_pieces(self, t_us: int, data: Buffer) -> list[Buffer]:
        """VoxelGrid of :func:`occupancy_payload`'s bytes: the layout's pose, X slices of Y rows of Z cells."""
        spec = self.topics["occupancy"]
        X, Y, Z = spec["grid_shape"]
        cs = spec["cell_stride"]
        assert nbytes(data) == X * Y * Z * cs, nbytes(data)
        rest = self._head_rest.get("occupancy")
        if rest is None:  # fields 2-10: the same for every grid (thread-safe: any thread computes the same bytes)
            s = float(spec["cell_size"])
            (px, py, pz), (qx, qy, qz, qw) = spec["pose"]["position"], spec["pose"]["orientation_xyzw"]
            rest = self._head_rest["occupancy"] = VoxelGrid(
                frame_id=spec["frame_id"],
                pose=Pose(position=Vector3(x=px, y=py, z=pz), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
                row_count=Y,
                column_count=Z,
                cell_size=Vector3(x=s, y=s, z=s),
                slice_stride=Y * Z * cs,
                row_stride=Z * cs,
                cell_stride=cs,
                fields=[PackedElementField(name=f["name"], offset=f["offset"], type=NUMERIC[f["type"]][0]) for f in spec["fields"]],
            ).SerializeToString()
        return [timestamp_field(t_us) + rest] + bytes_field_pieces(EMPTY, 11, data)[1:]  # data is field 11, the last

    def occupancy_chunk(self, t_us: int, arrays: dict[str, np.ndarray]) -> BuiltChunk:
        """The VoxelGrid of Occ3D arrays as a finished chunk of its own, compressed like the packed messages.

        Thread-safe after :meth:`register` ("occupancy"); the result goes to :meth:`write_chunk` in file order.
        """
        topic = self.topics["occupancy"]["topic"]
        assert topic in self._channel_ids, "register('occupancy') first"
        compression = self._compression["packed"]
        # compressed: built in this thread's scratch buffers and compressed before returning; uncompressed: the
        # chunk keeps the payload, so it gets buffers of its own
        data = occupancy_payload(arrays, reuse=bool(compression))
        b = ChunkBuilder()
        b.add(self._channel_ids[topic], int(t_us) * 1000, self._voxel_grid_pieces(t_us, data))
        if compression:  # the bytes before the payload go in the scratch buffer's free prefix: one contiguous record
            assert b.pieces[-1] is data
            b.pieces = [scratch_record(b"".join(b.pieces[:-1]), data)]
        return b.build(compression)

    def write_chunk(self, built: BuiltChunk) -> None:
        self._file.add_chunk(built)

    def write_sample(self, t_us: int, entry: dict) -> None:
        """The keyframe entry (the dict of the ``keyframes`` metadata) as a ``langocc.Sample`` on /sample."""
        self._write("sample", self.topics["sample"]["topic"], t_us, sample_message(self.layout, entry))

    def write_boxes(self, t_us: int, boxes: list[dict]) -> None:
        """A keyframe's sample_annotation boxes (:class:`~langocc.pipeline.nuscenes.annotations.AnnotationIndex`)
        as one SceneUpdate on the annotations topic, replacing the previous keyframe's."""
        spec = self.topics["annotations"]
        self._write_pieces("annotations", spec["topic"], t_us, SceneUpdate, [scene_update_bytes(t_us, boxes, spec["frame_id"])])

    # ------------------------------------------------------------ records
    def add_metadata(self, key: str, values: dict[str, str]) -> None:
        """A metadata record of string values, plus its ``crc32`` key (:func:`metadata_crc32`)."""
        record = {k: str(v) for k, v in values.items()}
        record["crc32"] = str(metadata_crc32(record))
        self._file.add_metadata(self.layout["metadata"][key]["name"], record)

    def add_attachment(self, key: str, data: bytes) -> None:
        spec = self.layout["attachments"][key]
        self._file.add_attachment(name=spec["name"], media_type=spec["media_type"], data=data)

    def finish(self) -> None:
        """Write the summary and footer and wait until every byte is written (idempotent)."""
        if not self._finished:
            self._file.finish()
            self.stream.close()
            self._finished = True

    def abort(self) -> None:
        """Stop the worker thread after an error (the caller deletes the partial file)."""
        try:
            self.stream.close()
        except BaseException:  # the original error matters, not the worker's
            pass

    @property
    def xxh3_128(self) -> str:
        """XXH3-128 (hex) of the whole file (after :meth:`finish`; ``xxhash.xxh3_128(data).hexdigest()``)."""
        return self.stream.output.hexdigest()

    @property
    def n_messages(self) -> int:
        return self._file.n_messages

    @property
    def n_bytes(self) -> int:
        return self.stream.n_bytes


@functools.lru_cache(maxsize=None)
def _descriptor_set(message_class: type) -> bytes:
    """The serialised FileDescriptorSet of a protobuf class (the MCAP schema data; built once per process)."""
    return build_file_descriptor_set(message_class).SerializeToString()


def _identity_pose() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
