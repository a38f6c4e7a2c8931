"""Read the per-scene MCAPs written by ``langocc ingest`` (layouts ``schemas/mcap_topics.v3.json``, ``.v2``, ``.v1``).

Every stage after ingest reads scenes only through this module::

    from langocc.pipeline.mcap_reader import open_scene, list_scenes
    for path in list_scenes(mcap_dir):                 # manifest order (scene order)
        with open_scene(path) as scene:                # SceneReader
            scene.info                                 # records.SceneInfo (+ instance table when synthetic)
            for kf in scene.keyframes():               # records.Keyframe, time-ordered
                kf.cameras["CAM_FRONT"].jpeg, .K, .T_world_ego, .T_ego_cam, .instance_png
                kf.lidar.points, kf.lidar.T_world_ego, kf.lidar.T_ego_lidar, kf.lidar.lidarseg, kf.lidar.instance_ids
                kf.occ.semantics / mask_lidar / mask_camera      # when ingested with --occ3d

Poses come from ``/tf`` at each sensor's own timestamp (T_world_ego: world -> base_link, T_ego_sensor:
base_link -> channel), intrinsics from ``/<camera>/camera_info``. Messages are streamed in log-time order and
grouped into keyframes by the ``keyframes`` metadata record, so memory holds about one keyframe at a time.
Each file is read with the layout it names (its ``scene`` metadata ``schema``): v3, which ingest writes, v2 (no
boxes, JSON /sample, no CRCs) or v1 (as v2, another order of the /occupancy/gt cells).

Corruption is detected by default: every byte the reader uses is covered by a CRC that is checked
(:mod:`~langocc.pipeline.mcap_integrity`; v1 / v2 files carry only the attachment CRCs), and any failure to decode
(a CRC mismatch, an lz4 / zstd error, bad UTF-8, a malformed record) is a :class:`~langocc.errors.DataError`
naming the file.
"""
from __future__ import annotations

import json
import os
import struct
from typing import IO, Any, Iterator, Optional

import numpy as np
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from langocc.errors import DataError, SchemaMismatchError
from langocc.geometry import make_transform
from langocc.pipeline.mcap_integrity import check_chunk_headers, read_attachments, read_footer, read_metadata
from langocc.pipeline.records import CAMERA_NAMES, LIDAR_NAME, CameraView, Keyframe, LidarSweep, Occ3DLabels, SceneInfo
from langocc.schemas import load_schema

LAYOUT_NAME = "mcap_topics.v3"
"""The layout ingest writes."""
READABLE_LAYOUTS = ("mcap_topics.v1", "mcap_topics.v2", "mcap_topics.v3")
"""Layouts this reader reads (a folder or file written with another one is a SchemaMismatchError)."""
WITH_CRCS = ("mcap_topics.v3",)
"""Layouts whose files carry every CRC (a missing one is corruption)."""
DECODE_ERRORS = (McapError, ValueError, EOFError, RuntimeError, struct.error, KeyError, IndexError, OverflowError,
                 MemoryError, zstandard.ZstdError, DecodeError)
"""What decoding a damaged file can raise (ValueError includes CRC mismatches, UnicodeDecodeError and JSON errors;
RuntimeError: lz4): each becomes a DataError naming the file."""
MANIFEST = "manifest.json"

_PROTO_CLASSES = {
    cls.DESCRIPTOR.full_name: cls for cls in (CameraCalibration, CompressedImage, FrameTransforms, PointCloud, VoxelGrid)
}
_NUMPY_OF_FIELD = {
    PackedElementField.UINT8: np.uint8,
    PackedElementField.UINT16: np.uint16,
    PackedElementField.FLOAT32: np.float32,
}


def list_scenes(mcap_dir: str) -> list[str]:
    """Paths of the scene MCAPs listed in ``mcap_dir/manifest.json``, in scene order."""
    path = os.path.join(mcap_dir, MANIFEST)
    try:
        with open(path) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise DataError(f"no {MANIFEST} in {mcap_dir}: run `langocc ingest --out {mcap_dir}` first") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"malformed manifest {path}: {exc}") from None
    if manifest.get("schema") not in READABLE_LAYOUTS:
        raise SchemaMismatchError(f"{path} was written with layout {manifest.get('schema')!r}; this reader reads {', '.join(READABLE_LAYOUTS)}")
    scenes = sorted(manifest.get("scenes", {}).items(), key=lambda kv: (kv[1].get("order", 0), kv[0]))
    out = []
    for name, entry in scenes:
        p = os.path.join(mcap_dir, entry["file"])
        if not os.path.isfile(p):
            raise DataError(f"{path} lists scene {name} but {p} is missing: rerun langocc ingest")
        out.append(p)
    return out


def open_scene(path: str) -> "SceneReader":
    """Open one scene MCAP (use as a context manager)."""
    return SceneReader(path)


def _transform(tf) -> np.ndarray:
    """T_parent_child (4x4 float64) of a foxglove FrameTransform."""
    t, q = tf.translation, tf.rotation
    return make_transform([t.x, t.y, t.z], [q.w, q.x, q.y, q.z])


def _point_fields(pc: PointCloud) -> dict[str, np.ndarray]:
    """Decode a packed PointCloud into one array per field."""
    dtype = np.dtype(
        {
            "names": [f.name for f in pc.fields],
            "formats": [np.dtype(_NUMPY_OF_FIELD[f.type]).newbyteorder("<") for f in pc.fields],
            "offsets": [f.offset for f in pc.fields],
            "itemsize": pc.point_stride,
        }
    )
    rec = np.frombuffer(pc.data, dtype=dtype)
    return {f.name: np.ascontiguousarray(rec[f.name]) for f in pc.fields}


class SceneReader:
    """One scene MCAP: :attr:`info` and :meth:`keyframes`."""

    def __init__(self, path: str):
        self.path = path
        try:
            self._file: IO[bytes] = open(path, "rb")
        except FileNotFoundError:
            raise DataError(f"missing scene MCAP {path}") from None
        try:
            self._open()
        except BaseException as exc:
            self._file.close()
            if isinstance(exc, DECODE_ERRORS):
                raise DataError(f"unreadable MCAP {path}: {type(exc).__name__}: {exc}") from None
            raise

    def _open(self) -> None:
        """Check the file's integrity records; read its metadata, attachments and layout."""
        path, f = self.path, self._file
        summary_crc = read_footer(f, path)
        f.seek(0)
        self._reader = SeekingReader(f, validate_crcs=True)
        summary = self._reader.get_summary()
        if summary is None:
            raise DataError(f"{path} has no summary section: not written by langocc ingest")
        metadata, unsigned = read_metadata(f, summary, path)
        scene_meta = metadata.get(load_schema(LAYOUT_NAME)["metadata"]["scene"]["name"])
        if scene_meta is None or "keyframes" not in metadata:
            raise DataError(f"{path} has no scene / keyframes metadata: not written by langocc ingest")
        if scene_meta.get("schema") not in READABLE_LAYOUTS:
            raise SchemaMismatchError(f"{path} was written with layout {scene_meta.get('schema')!r}; this reader reads {', '.join(READABLE_LAYOUTS)}")
        crcs = scene_meta["schema"] in WITH_CRCS
        if crcs and summary_crc == 0:
            raise DataError(f"corrupt MCAP {path}: layout {scene_meta['schema']} but no summary CRC")
        if crcs and unsigned:
            raise DataError(f"corrupt MCAP {path}: layout {scene_meta['schema']} but metadata record {unsigned[0]!r} has no crc32")
        check_chunk_headers(f, summary, path, require_crcs=crcs)
        attachments = read_attachments(f, summary, path)
        self.layout = load_schema(scene_meta["schema"])
        self._topics = self.layout["topics"]
        self._entries: list[dict] = json.loads(metadata[self.layout["metadata"]["keyframes"]["name"]]["json"])
        instances = attachments.get(self.layout["attachments"]["instances"]["name"])
        self.info = SceneInfo(
            scene_token=scene_meta["scene_token"],
            scene_name=scene_meta["scene_name"],
            log_token=scene_meta["log_token"],
            location=scene_meta["location"],
            description=scene_meta["description"],
            split=scene_meta["split"],
            n_keyframes=int(scene_meta["n_keyframes"]),
            dataroot_version=scene_meta["dataroot_version"],
            instances=json.loads(instances) if instances is not None else None,
        )
        self.metadata = scene_meta

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "SceneReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ keyframes
    def _topic(self, key: str, **fmt: str) -> str:
        return self._topics[key]["topic"].format(**fmt)

    def _wanted(self) -> dict[tuple[str, int], list[int]]:
        """(topic, log_time_ns) -> indices of the keyframes that need that message."""
        wanted: dict[tuple[str, int], list[int]] = {}

        def need(topic: str, t_us: int, k: int) -> None:
            lst = wanted.setdefault((topic, int(t_us) * 1000), [])
            if k not in lst:
                lst.append(k)

        for k, e in enumerate(self._entries):
            for channel, s in e["sensors"].items():
                t = s["timestamp_us"]
                need(self._topic("tf"), t, k)
                if channel == LIDAR_NAME:
                    need(self._topic("lidar"), t, k)
                else:
                    need(self._topic("camera_image", camera=channel), t, k)
                    need(self._topic("camera_info", camera=channel), t, k)
                    if s.get("has_instance"):
                        need(self._topic("instance_image", camera=channel), t, k)
            if e.get("has_occ"):
                need(self._topic("occupancy"), e["occ_timestamp_us"], k)
        return wanted

    def keyframes(self) -> Iterator[Keyframe]:
        """Yield the scene's keyframes in time order, each with cameras, LiDAR and (when present) Occ3D labels."""
        try:
            yield from self._keyframes()
        except DECODE_ERRORS as exc:
            raise DataError(f"unreadable MCAP {self.path}: {type(exc).__name__}: {exc}") from None

    def _keyframes(self) -> Iterator[Keyframe]:
        wanted = self._wanted()
        n_needed = [0] * len(self._entries)
        for ks in wanted.values():
            for k in ks:
                n_needed[k] += 1
        buffers: list[Optional[dict]] = [{} for _ in self._entries]
        done: dict[int, Keyframe] = {}
        next_k = 0
        topics = sorted({topic for topic, _ in wanted})
        for schema, channel, message in self._reader.iter_messages(topics=topics, log_time_order=True):
            ks = wanted.get((channel.topic, message.log_time))
            if not ks:
                continue  # a sweep, or a message no keyframe uses
            decoded = self._decode(schema, channel, message.data)
            for k in ks:
                buf = buffers[k]
                buf[(channel.topic, message.log_time)] = decoded
                if len(buf) == n_needed[k]:
                    done[k] = self._assemble(k, buf)
                    buffers[k] = None
            while next_k in done:
                yield done.pop(next_k)
                next_k += 1
        if next_k != len(self._entries):
            missing = [self._entries[k]["sample_token"] for k in range(next_k, len(self._entries)) if k not in done]
            raise DataError(f"{self.path}: keyframes {missing[:3]} lack messages (file truncated or not from langocc ingest)")

    def _decode(self, schema, channel, data: bytes) -> Any:
        if channel.message_encoding == "json":
            return json.loads(data)
        cls = _PROTO_CLASSES.get(schema.name if schema is not None else "")
        if cls is None:
            raise SchemaMismatchError(f"{self.path}: topic {channel.topic} has schema {schema.name if schema else None}, not in {self.layout['id']}")
        return cls.FromString(data)

    def _tf(self, buf: dict, t_us: int, child: str) -> np.ndarray:
        msg: FrameTransforms = buf[(self._topic("tf"), t_us * 1000)]
        for tf in msg.transforms:
            if tf.child_frame_id == child:
                return _transform(tf)
        raise DataError(f"{self.path}: /tf at {t_us} us has no transform to {child}")

    def _assemble(self, k: int, buf: dict) -> Keyframe:
        e = self._entries[k]
        ego = self.layout["frames"]["ego"]
        cameras: dict[str, CameraView] = {}
        lidar: Optional[LidarSweep] = None
        for channel in [c for c in CAMERA_NAMES if c in e["sensors"]] + [c for c in e["sensors"] if c not in CAMERA_NAMES]:
            s = e["sensors"][channel]
            t = s["timestamp_us"]
            T_world_ego = self._tf(buf, t, ego)
            T_ego_sensor = self._tf(buf, t, channel)
            if channel == LIDAR_NAME:
                pc: PointCloud = buf[(self._topic("lidar"), t * 1000)]
                points, labels = _decode_lidar(pc, self._topics["lidar"])
                lidar = LidarSweep(
                    sample_data_token=s["sample_data_token"],
                    timestamp_us=t,
                    points=points,
                    T_world_ego=T_world_ego,
                    T_ego_lidar=T_ego_sensor,
                    lidarseg=labels.get("lidarseg"),
                    instance_ids=labels.get("instance"),
                )
                continue
            info: CameraCalibration = buf[(self._topic("camera_info", camera=channel), t * 1000)]
            image: CompressedImage = buf[(self._topic("camera_image", camera=channel), t * 1000)]
            inst = buf.get((self._topic("instance_image", camera=channel), t * 1000))
            cameras[channel] = CameraView(
                name=channel,
                sample_data_token=s["sample_data_token"],
                timestamp_us=t,
                jpeg=image.data,
                width=info.width,
                height=info.height,
                K=np.array(info.K, dtype=np.float64).reshape(3, 3),
                T_world_ego=T_world_ego,
                T_ego_cam=T_ego_sensor,
                instance_png=inst.data if inst is not None else None,
            )
        occ = None
        if e.get("has_occ"):
            occ = _decode_occupancy(buf[(self._topic("occupancy"), e["occ_timestamp_us"] * 1000)], self._topics["occupancy"])
        return Keyframe(
            scene_token=e["scene_token"],
            scene_name=e["scene_name"],
            sample_token=e["sample_token"],
            index=e["index"],
            timestamp_us=e["timestamp_us"],
            split=e["split"],
            cameras=cameras,
            lidar=lidar,
            occ=occ,
            extras={"sample": e},
        )


def _decode_lidar(pc: PointCloud, spec: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(N, 5) float32 x, y, z, intensity, ring and the label columns present (lidarseg uint8, instance uint16)."""
    names = [f["name"] for f in spec["fields"]]
    if pc.point_stride == spec["point_stride"] and [f.name for f in pc.fields] == names:
        return np.frombuffer(pc.data, dtype="<f4").reshape(-1, len(names)).copy(), {}
    cols = _point_fields(pc)
    missing = [n for n in names if n not in cols]
    if missing:
        raise SchemaMismatchError(f"/LIDAR_TOP PointCloud lacks fields {missing}")
    points = np.stack([cols[n].astype(np.float32, copy=False) for n in names], axis=1)
    return points, {f["name"]: cols[f["name"]] for f in spec["label_fields"] if f["name"] in cols}


def _decode_occupancy(grid: VoxelGrid, spec: dict) -> Occ3DLabels:
    """VoxelGrid -> Occ3D arrays [x, y, z] uint8, for the occupancy spec of the file's layout (see
    :func:`occupancy_arrays`); the grid's shape and strides must be the layout's."""
    X, Y, Z = spec["grid_shape"]
    cs = spec["cell_stride"]
    columns, rows = (Z, Y) if spec.get("data_order") == "x_desc_y_z" else (X, Y)
    if (grid.column_count, grid.row_count, grid.cell_stride, grid.row_stride, grid.slice_stride) != (columns, rows, cs, columns * cs, columns * rows * cs) \
            or len(grid.data) != X * Y * Z * cs:
        raise SchemaMismatchError(f"/occupancy/gt grid is {grid.column_count} columns x {grid.row_count} rows, stride {grid.cell_stride}, "
                                  f"{len(grid.data)} bytes; layout {spec.get('data_order', 'z_y_x')} expects {columns} x {rows} x {X * Y * Z // (columns * rows)} cells of {cs}")
    offsets = {f.name: f.offset for f in grid.fields}
    missing = [n for n in ("semantics", "mask_lidar", "mask_camera") if n not in offsets]
    if missing:
        raise SchemaMismatchError(f"/occupancy/gt grid lacks fields {missing}")
    arrays = occupancy_arrays(grid.data, spec, offsets)
    return Occ3DLabels(**{n: arrays[n] for n in ("semantics", "mask_lidar", "mask_camera")})


def occupancy_arrays(data: bytes, spec: dict, offsets: Optional[dict[str, int]] = None) -> dict[str, np.ndarray]:
    """VoxelGrid data -> field name -> Occ3D [x, y, z] uint8 array (contiguous), for a layout's occupancy spec.

    v2 (``data_order`` "x_desc_y_z"): ``data[(((X - 1 - x) * Y + y) * Z + z) * cell_stride + offset] = a[x, y, z]``
    (a reversed view, no transpose); v1: ``data[((z * Y + y) * X + x) * cell_stride + offset] = a[x, y, z]``.
    ``offsets``: field offsets (default: the spec's).
    """
    X, Y, Z = spec["grid_shape"]
    F = spec["cell_stride"]
    if offsets is None:
        offsets = {f["name"]: f["offset"] for f in spec["fields"]}
    if spec.get("data_order") == "x_desc_y_z":
        xyzf = np.frombuffer(data, dtype=np.uint8).reshape(X, Y, Z, F)[::-1]
    else:
        xyzf = np.frombuffer(data, dtype=np.uint8).reshape(Z, Y, X, F).transpose(2, 1, 0, 3)
    return {name: np.ascontiguousarray(xyzf[..., off]) for name, off in offsets.items()}
