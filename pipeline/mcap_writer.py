"""Write one scene's messages into an MCAP file with the Foxglove protobuf schemas (layout: mcap_topics.v1).

:class:`SceneMcapWriter` owns the topic names, frame ids, field layouts and message types, all taken from
``schemas/mcap_topics.v1.json`` (the reader loads the same file). Inputs are nuScenes values (metres,
quaternions w, x, y, z, microseconds); log times are written as nanoseconds. Image and point payloads are passed
through as bytes. The output stream is hashed as it is written (:attr:`SceneMcapWriter.sha256`).
"""
from __future__ import annotations

import hashlib
import json
import queue
import threading
from dataclasses import dataclass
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
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from langocc.schemas import load_schema

LAYOUT_NAME = "mcap_topics.v1"
COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
LIBRARY = "langocc ingest (mcap_topics.v1)"  # fixed header string: same input -> same bytes

_NUMERIC = {
    "UINT8": (PackedElementField.UINT8, np.uint8),
    "UINT16": (PackedElementField.UINT16, np.uint16),
    "FLOAT32": (PackedElementField.FLOAT32, np.float32),
}


def layout() -> dict[str, Any]:
    """The topic layout both writer and reader use."""
    return load_schema(LAYOUT_NAME)


def topic_name(key: str, **fmt: str) -> str:
    """Topic of a layout entry, e.g. ``topic_name("camera_image", camera="CAM_FRONT")`` -> "/CAM_FRONT/image"."""
    return layout()["topics"][key]["topic"].format(**fmt)


def stamp(t_us: int) -> Timestamp:
    """protobuf Timestamp of integer microseconds."""
    return Timestamp(seconds=t_us // 1_000_000, nanos=(t_us % 1_000_000) * 1000)


@dataclass
class PackedPoints:
    """PointCloud payload: ``data`` holds ``stride``-byte points with ``fields`` = [(name, offset, type name)]."""

    data: bytes
    stride: int
    fields: list[tuple[str, int, str]]


def pack_lidar(pcd_bin: bytes, labels: Optional[dict[str, np.ndarray]] = None) -> PackedPoints:
    """The .pcd.bin bytes (float32 (N, 5)), plus per-point label fields when given (layout: topics.lidar).

    Without labels the bytes pass through unchanged (stride 20). Labels (``lidarseg`` uint8, ``instance``
    uint16, shape (N,)) follow byte 20 in the layout's order at their natural alignment; the stride is rounded
    up to a multiple of 4.
    """
    spec = layout()["topics"]["lidar"]
    base = [(f["name"], f["offset"], f["type"]) for f in spec["fields"]]
    stride = spec["point_stride"]
    if not labels:
        return PackedPoints(pcd_bin, stride, base)
    unknown = set(labels) - {f["name"] for f in spec["label_fields"]}
    assert not unknown, f"label fields {unknown} are not in the layout"
    n = len(pcd_bin) // stride
    fields, offset = list(base), stride
    for f in spec["label_fields"]:
        if f["name"] in labels:
            size = np.dtype(_NUMERIC[f["type"]][1]).itemsize
            offset = -(-offset // size) * size
            fields.append((f["name"], offset, f["type"]))
            offset += size
    point_stride = -(-offset // 4) * 4
    dtype = np.dtype({
        "names": ["base"] + [name for name, _, _ in fields[len(base):]],
        "formats": [np.dtype((np.uint8, stride))] + [np.dtype(_NUMERIC[t][1]).newbyteorder("<") for _, _, t in fields[len(base):]],
        "offsets": [0] + [o for _, o, _ in fields[len(base):]],
        "itemsize": point_stride,
    })
    rec = np.zeros(n, dtype=dtype)
    rec["base"] = np.frombuffer(pcd_bin, dtype=np.uint8).reshape(n, stride)
    for name, _, _ in fields[len(base):]:
        col = labels[name]
        assert col.shape == (n,), f"{name} has shape {col.shape}, expected ({n},)"
        rec[name] = col
    return PackedPoints(rec.tobytes(), point_stride, fields)


def occupancy_payload(arrays: dict[str, np.ndarray]) -> bytes:
    """VoxelGrid data of Occ3D arrays ([x, y, z] uint8 each): cells of interleaved fields in [z, y, x] order.

    ``data[((z * Y + y) * X + x) * cell_stride + offset(field)] = arrays[field][x, y, z]`` (Foxglove's order:
    depth slices of rows of cells).
    """
    spec = layout()["topics"]["occupancy"]
    X, Y, Z = spec["grid_shape"]
    zyxf = np.zeros((Z, Y, X, spec["cell_stride"]), dtype=np.uint8)
    for f in spec["fields"]:
        a = arrays[f["name"]]
        assert a.shape == (X, Y, Z), f"{f['name']} has shape {a.shape}, expected {(X, Y, Z)}"
        zyxf[..., f["offset"]] = a.T  # [x, y, z] -> [z, y, x]
    return zyxf.tobytes()


class BackgroundSink:
    """Writes output bytes and updates sha256 digests on a worker thread (hashlib and file writes release the GIL).

    ``output`` is the sha256 of every byte written. :meth:`close` waits for the queue and re-raises a worker error.
    """

    def __init__(self, raw: IO[bytes], max_queued: int = 64):
        self.raw = raw
        self.output = hashlib.sha256()
        self.n_bytes = 0
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="mcap-sink", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue
            try:
                self.raw.write(item)
                self.output.update(item)
            except BaseException as exc:  # surfaced on the caller's thread
                self._error = exc

    def write(self, data) -> int:
        if self._error is not None:
            raise self._error
        data = bytes(data) if not isinstance(data, bytes) else data
        self._queue.put(data)
        self.n_bytes += len(data)
        return len(data)

    def tell(self) -> int:
        return self.n_bytes

    def flush(self) -> None:
        """No-op: the worker writes in order; :meth:`close` drains it."""

    def close(self) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        if self._error is not None:
            raise self._error
        self.raw.flush()


class SceneMcapWriter:
    """Explicit lifecycle: construct (writes the header), ``write_*``, ``finish()`` (writes the index), ``close()``.

    Chunks hold either 'packed' messages (compressed with ``compression``) or 'raw' ones (JPEG / PNG payloads,
    never compressed again); a chunk is closed whenever the group changes, so callers write each window's packed
    messages, then its raw ones (see the layout's ``chunk_groups``). Chunk CRCs are not computed: the whole file's
    sha256 (:attr:`sha256`, computed on a worker thread as bytes are written) is recorded in the manifest instead.
    """

    def __init__(self, raw: IO[bytes], compression: str = "lz4", chunk_size: int = 1024 * 1024):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        self.layout = layout()
        self.topics = self.layout["topics"]
        self.frames = self.layout["frames"]
        self.stream = BackgroundSink(raw)
        self._compression = {"packed": COMPRESSIONS[compression], "raw": COMPRESSIONS[self.layout["chunk_groups"]["raw"]]}
        self._writer = McapWriter(self.stream, chunk_size=chunk_size, compression=self._compression["packed"], enable_crcs=False)
        assert hasattr(self._writer, "_Writer__compression"), "mcap.writer.Writer layout changed: per-chunk compression needs it"
        self._group = "packed"
        self._group_has_messages = False
        self._writer.start(profile=self.layout["profile"], library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._finished = False
        self.n_messages = 0

    # ------------------------------------------------------------ plumbing
    def _channel(self, topic: str, key: str, message_class: Optional[type] = None) -> int:
        if topic in self._channel_ids:
            return self._channel_ids[topic]
        spec = self.topics[key]
        if spec["encoding"] == "protobuf":
            name = message_class.DESCRIPTOR.full_name
            assert name == spec["schema"], f"layout says {spec['schema']} for {key}, writer has {name}"
            if name not in self._schema_ids:
                fds = build_file_descriptor_set(message_class).SerializeToString()
                self._schema_ids[name] = self._writer.register_schema(name=name, encoding="protobuf", data=fds)
            schema_id = self._schema_ids[name]
        else:
            name = spec["schema"]
            if name not in self._schema_ids:
                data = json.dumps(self.layout["sample_json_schema"], sort_keys=True).encode()
                self._schema_ids[name] = self._writer.register_schema(name=name, encoding=spec["schema_encoding"], data=data)
            schema_id = self._schema_ids[name]
        cid = self._writer.register_channel(topic=topic, message_encoding=spec["encoding"], schema_id=schema_id)
        self._channel_ids[topic] = cid
        return cid

    def _write(self, key: str, topic: str, t_us: int, message: Any) -> None:
        if isinstance(message, (bytes, bytearray)):
            cid = self._channel(topic, key)
            data = bytes(message)
        else:
            cid = self._channel(topic, key, type(message))
            data = message.SerializeToString()
        group = self.topics[key].get("chunk_group", "packed")
        if group != self._group:
            if self._group_has_messages:
                self._writer.flush()  # closes the chunk of the other group
            self._writer._Writer__compression = self._compression[group]  # per-chunk compression (MCAP allows it)
            self._group = group
        self._group_has_messages = True
        t_ns = int(t_us) * 1000
        self._writer.add_message(channel_id=cid, log_time=t_ns, publish_time=t_ns, data=data, sequence=0)
        self.n_messages += 1

    # ------------------------------------------------------------ messages
    def write_tf(self, t_us: int, transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]]) -> None:
        """One FrameTransforms at t: each entry (parent, child, translation xyz, rotation wxyz) is T_parent_child."""
        msg = FrameTransforms()
        for parent, child, t, q in transforms:
            w, x, y, z = (float(v) for v in q)
            msg.transforms.append(
                FrameTransform(
                    timestamp=stamp(t_us),
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                    rotation=Quaternion(x=x, y=y, z=z, w=w),
                )
            )
        self._write("tf", self.topics["tf"]["topic"], t_us, msg)

    def write_camera_info(self, camera: str, t_us: int, K: Sequence[Sequence[float]], width: int, height: int) -> None:
        """camera_info at t: K, P = [K | 0], R = I, size, zero plumb_bob distortion (nuScenes images are undistorted)."""
        info_spec = self.topics["camera_info"]
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.hstack([K, np.zeros((3, 1))])
        info = CameraCalibration(
            timestamp=stamp(t_us),
            frame_id=info_spec["frame_id"].format(camera=camera),
            width=int(width),
            height=int(height),
            distortion_model=info_spec["distortion_model"],
            D=[0.0] * 5,
            K=K.ravel().tolist(),
            R=np.eye(3).ravel().tolist(),
            P=P.ravel().tolist(),
        )
        self._write("camera_info", info_spec["topic"].format(camera=camera), t_us, info)

    def write_camera_image(self, camera: str, t_us: int, jpeg: bytes) -> None:
        """The JPEG bytes as a CompressedImage (passed through)."""
        self._write_image("camera_image", camera, t_us, jpeg)

    def write_instance_image(self, camera: str, t_us: int, png: bytes) -> None:
        self._write_image("instance_image", camera, t_us, png)

    def _write_image(self, key: str, camera: str, t_us: int, data: bytes) -> None:
        spec = self.topics[key]
        msg = CompressedImage(timestamp=stamp(t_us), frame_id=spec["frame_id"].format(camera=camera), data=data, format=spec["format"])
        self._write(key, spec["topic"].format(camera=camera), t_us, msg)

    def write_lidar(self, t_us: int, points: "PackedPoints") -> None:
        """A LIDAR_TOP PointCloud in the sensor frame (:func:`pack_lidar` builds ``points``)."""
        spec = self.topics["lidar"]
        fields = [PackedElementField(name=n, offset=o, type=_NUMERIC[t][0]) for n, o, t in points.fields]
        msg = PointCloud(timestamp=stamp(t_us), frame_id=spec["frame_id"], pose=_identity_pose(), point_stride=points.stride, fields=fields, data=points.data)
        self._write("lidar", spec["topic"], t_us, msg)

    def write_occupancy(self, t_us: int, arrays: dict[str, np.ndarray]) -> None:
        """Occ3D arrays ([x, y, z] uint8) as one VoxelGrid (see :func:`occupancy_payload`)."""
        self.write_occupancy_payload(t_us, occupancy_payload(arrays))

    def write_occupancy_payload(self, t_us: int, data: bytes) -> None:
        """A VoxelGrid whose data is :func:`occupancy_payload`'s bytes; pose = grid origin in the ego frame."""
        spec = self.topics["occupancy"]
        X, Y, Z = spec["grid_shape"]
        cs = spec["cell_stride"]
        assert len(data) == X * Y * Z * cs, len(data)
        x0, y0, z0 = spec["grid_bounds"][:3]
        s = float(spec["cell_size"])
        msg = VoxelGrid(
            timestamp=stamp(t_us),
            frame_id=spec["frame_id"],
            pose=Pose(position=Vector3(x=x0, y=y0, z=z0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
            row_count=Y,
            column_count=X,
            cell_size=Vector3(x=s, y=s, z=s),
            slice_stride=X * Y * cs,
            row_stride=X * cs,
            cell_stride=cs,
            fields=[PackedElementField(name=f["name"], offset=f["offset"], type=_NUMERIC[f["type"]][0]) for f in spec["fields"]],
            data=data,
        )
        self._write("occupancy", spec["topic"], t_us, msg)

    def write_sample(self, t_us: int, entry: dict) -> None:
        """The keyframe entry as a JSON message on /sample."""
        self._write("sample", self.topics["sample"]["topic"], t_us, json.dumps(entry, sort_keys=True).encode())

    # ------------------------------------------------------------ records
    def add_metadata(self, key: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(self.layout["metadata"][key]["name"], {k: str(v) for k, v in values.items()})

    def add_attachment(self, key: str, data: bytes) -> None:
        spec = self.layout["attachments"][key]
        self._writer.add_attachment(create_time=0, log_time=0, name=spec["name"], media_type=spec["media_type"], data=data)

    def finish(self) -> None:
        """Write the summary and footer and wait until every byte is written (idempotent)."""
        if not self._finished:
            self._writer.finish()
            self.stream.close()
            self._finished = True

    def abort(self) -> None:
        """Stop the worker thread after an error (the caller deletes the partial file)."""
        try:
            self.stream.close()
        except BaseException:  # the original error matters, not the worker's
            pass

    @property
    def sha256(self) -> str:
        return self.stream.output.hexdigest()


    @property
    def n_bytes(self) -> int:
        return self.stream.n_bytes


def _identity_pose() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
