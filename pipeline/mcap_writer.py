"""Write one scene's messages into an MCAP file with the Foxglove protobuf schemas (layout: mcap_topics.v2).

:class:`SceneMcapWriter` owns the topic names, frame ids, field layouts and message types, all taken from
``schemas/mcap_topics.v2.json`` (the reader loads the same file, and still reads v1 files). Inputs are nuScenes values (metres,
quaternions w, x, y, z, microseconds); log times are written as nanoseconds. Image and point payloads are passed
through without copies: their protobuf messages are written as the serialised fields before the payload, the
payload buffer itself and the fields after it (byte-identical to ``SerializeToString`` of the whole message), and the
MCAP records are built by :class:`McapFile` (the format's records, written as a list of buffers) instead of the
``mcap`` package's writer, which copies every payload three times. The output stream is written and hashed on a
worker thread as it is produced (:attr:`SceneMcapWriter.xxh3_128`).
"""
from __future__ import annotations

import functools
import io
import json
import os
import queue
import struct
import threading
from dataclasses import dataclass, field
from typing import IO, Any, Optional, Sequence, Union

import cv2
import xxhash
import lz4.frame
import numpy as np
import zstandard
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
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap_protobuf.schema import build_file_descriptor_set

from langocc.schemas import load_schema

LAYOUT_NAME = "mcap_topics.v2"
COMPRESSIONS = {"none": "", "lz4": "lz4", "zstd": "zstd"}
"""--compression name -> MCAP chunk compression string."""
ZSTD_LEVEL = 1
"""zstd level of compressed chunks (level 1: the Occ3D grids shrink ~280x at ~1 GB/s; level 3 gains <20 % more)."""
MAGIC = b"\x89MCAP0\r\n"
MIN_COMPRESSED_CHUNK = 64 * 1024
"""Chunks of packed messages smaller than this are written uncompressed: a keyframe window's tf, camera_info and
/sample messages are ~8 kB, which compression would shrink by a few kB at the price of a compressor call on the
writer thread (each call gives up the GIL and waits to get it back: ~0.6 ms per call under load, measured with
cProfile). Occ3D grid chunks are always compressed."""
Buffer = Union[bytes, bytearray, memoryview]
LIBRARY = "langocc ingest (mcap_topics.v2)"  # fixed header string: same input -> same bytes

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


@functools.lru_cache(maxsize=4096)
def timestamp_field(t_us: int) -> bytes:
    """Field 1 (``timestamp``) of a Foxglove message serialised: tag, length, Timestamp of ``t_us``.

    Every Foxglove message here has its timestamp as field 1, so this followed by the message's other fields
    serialised equals ``SerializeToString`` of the whole message (protobuf writes fields in number order; tested).
    Cached: the tf, camera_info, image and point messages of one sensor time share it.
    """
    body = stamp(t_us).SerializeToString()
    return b"\x0a" + _varint(len(body)) + body


@dataclass
class PackedPoints:
    """PointCloud payload: ``data`` holds ``stride``-byte points with ``fields`` = [(name, offset, type name)]."""

    data: Buffer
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
    for name, _, _ in fields[len(base):]:
        assert labels[name].shape == (n,), f"{name} has shape {labels[name].shape}, expected ({n},)"
    if stride == 20 and point_stride == 24:  # the labels fill one 32-bit word after the 5 floats: one cv2.merge
        word = np.zeros(n, np.uint32)
        for name, off, _ in fields[len(base):]:
            word |= labels[name].astype(np.uint32) << np.uint32(8 * (off - stride))
        out = np.empty((n, 6), np.float32)  # the float32 dtype only carries bits: merge copies them unchanged
        cv2.merge([np.frombuffer(pcd_bin, np.float32).reshape(n, 1, 5), word.view(np.float32).reshape(n, 1, 1)], dst=out.reshape(n, 1, 6))
        return PackedPoints(memoryview(out.view(np.uint8).reshape(-1)), point_stride, fields)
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
    return PackedPoints(memoryview(rec.view(np.uint8)), point_stride, fields)


class _Scratch(threading.local):
    """Per-thread buffers of :func:`occupancy_payload` (reused: fresh 2 MB buffers per grid cost page faults)."""

    buffers: Optional[dict] = None


_SCRATCH = _Scratch()
_EMPTY = CompressedImage()  # a message serialising to b"" (the "before" of a payload after a cached timestamp field)


def occupancy_payload(arrays: dict[str, np.ndarray], reuse: bool = False) -> memoryview:
    """VoxelGrid data of Occ3D arrays ([x, y, z] uint8 each), layout v2: cells of interleaved fields, x reversed.

    ``data[(((X - 1 - x) * Y + y) * Z + z) * cell_stride + offset(field)] = arrays[field][x, y, z]``: the arrays
    keep their own memory order (Foxglove's columns / rows / slices are Occ3D's z / y / -x, and the grid's pose
    rotates them into place, see the layout), so building it is one interleave (cv2.merge) and one reversal of
    the X slabs (cv2.flip), ~3x cheaper than v1's transpose to [z, y, x]. ``reuse``: build in this thread's
    scratch buffers (the result is overwritten by the thread's next call; for callers that consume it at once).
    """
    spec = layout()["topics"]["occupancy"]
    X, Y, Z = spec["grid_shape"]
    fields = sorted(spec["fields"], key=lambda f: f["offset"])
    assert [f["offset"] for f in fields] == list(range(spec["cell_stride"])), "dense cells"
    F = len(fields)
    buf = _SCRATCH.buffers if reuse else None
    if buf is None or buf["shape"] != (X, Y, Z, F):
        full = np.empty(OCC_PREFIX + X * Y * Z * F, np.uint8)  # room in front for the record's other bytes
        buf = {"shape": (X, Y, Z, F), "cells": np.empty((X, Y * Z * F), np.uint8), "full": full, "out": full[OCC_PREFIX:].reshape(X, Y * Z * F)}
        if reuse:
            _SCRATCH.buffers = buf
    planes = []
    for f in fields:
        a = arrays[f["name"]]
        assert a.shape == (X, Y, Z), f"{f['name']} has shape {a.shape}, expected {(X, Y, Z)}"
        planes.append(np.ascontiguousarray(a, dtype=np.uint8).reshape(X, Y * Z))
    if F > 1:
        cv2.merge(planes, dst=buf["cells"].reshape(X, Y * Z, F))
        cells = buf["cells"]
    else:
        cells = planes[0]
    cv2.flip(cells, 0, dst=buf["out"])  # rows (x) reversed
    return memoryview(buf["out"].reshape(-1))


OCC_PREFIX = 256
"""Bytes kept free before each scratch grid payload, where :meth:`SceneMcapWriter.occupancy_chunk` puts the
message record and VoxelGrid head so the chunk's records are one contiguous buffer for one compressor call."""


# ---------------------------------------------------------------------------- protobuf wire format
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def nbytes(buf: Buffer) -> int:
    return buf.nbytes if isinstance(buf, memoryview) else len(buf)


def bytes_field_pieces(before: Any, field_number: int, payload: Buffer, after: Optional[Any] = None) -> list[Buffer]:
    """A protobuf message as buffers: ``before`` (the fields numbered below ``field_number``) serialised, the
    bytes field's tag and length, ``payload`` itself (not copied), ``after`` (the higher-numbered fields).

    protobuf serialises known fields in field-number order, so the concatenation equals ``SerializeToString``
    of the whole message (tested); an empty payload is omitted as proto3 does.
    """
    pieces: list[Buffer] = [before.SerializeToString()]
    n = nbytes(payload)
    if n:
        pieces += [_varint((field_number << 3) | 2) + _varint(n), payload]
    if after is not None:
        pieces.append(after.SerializeToString())
    return pieces


# ---------------------------------------------------------------------------- MCAP records
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the (time, offset) pairs  # opcode, record length, start, end, uncompressed size, uncompressed crc


class _Compressors(threading.local):
    """Per-thread zstd context, reused across chunks (a fresh one per chunk costs more than a packed chunk's
    compression)."""

    zstd: Optional[zstandard.ZstdCompressor] = None


_COMPRESSORS = _Compressors()


def _compress(pieces: Sequence[Buffer], compression: str, size: int) -> bytes:
    """One compressed frame of the concatenated pieces, made by one call into the compressor: the small pieces
    of a packed chunk are joined first (~10 kB), so each chunk costs one GIL release and re-acquisition, not one
    per piece (each of those waits for whichever thread holds the GIL; ~0.15-0.6 ms each under load, measured
    with cProfile). Large payloads reach here as one contiguous piece (see :meth:`SceneMcapWriter.occupancy_chunk`)."""
    data = pieces[0] if len(pieces) == 1 else b"".join(pieces)
    assert nbytes(data) == size, (nbytes(data), size)
    if compression == "lz4":  # LZ4 frame: 64 KB linked blocks, level 0, content size stored, no checksums
        return lz4.frame.compress(data, store_size=True)
    if compression == "zstd":
        z = _COMPRESSORS.zstd
        if z is None:
            z = _COMPRESSORS.zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        return z.compress(data)
    raise ValueError(f"unknown chunk compression {compression!r}")


@dataclass
class BuiltChunk:
    """A finished Chunk record (its buffers) and what its ChunkIndex and MessageIndex records need.

    Position-independent (message offsets are relative to the chunk's records), so it may be built on any thread
    and written later.
    """

    pieces: list[Buffer]
    length: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    start: int
    end: int
    index: dict[int, list[tuple[int, int]]]  # channel id -> [(log time, offset in the uncompressed records)]


@dataclass
class ChunkBuilder:
    """Message records of one chunk in the making, kept as a list of buffers (payloads are not copied)."""

    pieces: list[Buffer] = field(default_factory=list)
    size: int = 0
    start: int = 0
    end: int = 0
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)

    def add(self, channel_id: int, t_ns: int, payload: Sequence[Buffer]) -> None:
        n = sum(nbytes(p) for p in payload)
        if not self.index:
            self.start = self.end = t_ns
        self.start, self.end = min(self.start, t_ns), max(self.end, t_ns)
        self.index.setdefault(channel_id, []).append((t_ns, self.size))
        self.pieces.append(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + n, channel_id, 0, t_ns, t_ns))
        self.pieces.extend(payload)
        self.size += 9 + _MESSAGE_FIXED + n

    def build(self, compression: str) -> BuiltChunk:
        """The Chunk record (``compression``: "" | "lz4" | "zstd"); CRCs are 0 (the manifest's xxh3_128 covers the file)."""
        if compression:
            body: list[Buffer] = [_compress(self.pieces, compression, self.size)]
            csize = len(body[0])
        else:
            body, csize = list(self.pieces), self.size
        comp = compression.encode()
        head = (
            _CHUNK_HEAD.pack(Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + csize, self.start, self.end, self.size, 0)
            + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", csize)
        )
        return BuiltChunk([head, *body], len(head) + csize, compression, csize, self.size, self.start, self.end, self.index)


def single_message_chunk(channel_id: int, t_ns: int, payload: Sequence[Buffer], compression: str) -> BuiltChunk:
    """A chunk holding one message (built off the writer thread, e.g. an Occ3D grid compressed on a reader thread)."""
    b = ChunkBuilder()
    b.add(channel_id, t_ns, payload)
    return b.build(compression)


def _record(*records: Any) -> bytes:
    rb = RecordBuilder()
    for r in records:
        r.write(rb)
    return rb.end()


class BackgroundSink:
    """Writes output buffers on a worker thread (one ``writev`` per list of buffers) and feeds them to an
    XXH3-128 digest right after, in order.

    ``output`` is the XXH3-128 hash of every byte written (the content hash rsync uses by default; ~8 GB/s here
    against sha256's ~0.7-1.1 GB/s, which cost more CPU than ``cp`` spends copying the same bytes);
    :attr:`n_bytes` counts the bytes handed over (= the file offset of the next one). :meth:`close` waits for the
    queue and re-raises a worker error.
    """

    def __init__(self, raw: IO[bytes], max_queued: int = 64):
        self.raw = raw
        self._fd = _file_descriptor(raw)
        self.output = xxhash.xxh3_128()
        self.n_bytes = 0
        self._error: Optional[BaseException] = None
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self._thread = threading.Thread(target=self._run, name="mcap-write", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        write, update, q, fd = self.raw.write, self.output.update, self._queue, self._fd
        while True:
            pieces = q.get()
            if pieces is None:
                return
            if self._error is not None:
                continue
            try:
                if fd is not None:
                    _writev_all(fd, pieces)  # one syscall (one GIL release) per list, not one per piece
                else:
                    for p in pieces:
                        write(p)
                for p in pieces:
                    update(p)
            except BaseException as exc:  # surfaced on the caller's thread
                self._error = exc

    def write_pieces(self, pieces: list[Buffer]) -> None:
        """Queue buffers to be written in order (the caller must not modify them afterwards)."""
        if self._error is not None:
            raise self._error
        self._queue.put(pieces)
        self.n_bytes += sum(nbytes(p) for p in pieces)

    def write(self, data: Buffer) -> int:
        self.write_pieces([data])
        return nbytes(data)

    def tell(self) -> int:
        return self.n_bytes

    def close(self) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error
        self.raw.flush()


def _file_descriptor(raw: IO[bytes]) -> Optional[int]:
    """The OS file descriptor under ``raw`` (flushed, so direct writes follow its buffered ones), or None."""
    try:
        fd = raw.fileno()
    except (AttributeError, OSError, io.UnsupportedOperation):
        return None
    raw.flush()
    return fd


_IOV_MAX = 1024


def _writev_all(fd: int, pieces: Sequence[Buffer]) -> None:
    """Write every buffer, in order, with as few ``writev`` calls as the kernel allows (short writes resumed)."""
    views = [p for p in pieces if nbytes(p)]
    while views:
        n = os.writev(fd, views[:_IOV_MAX])
        while n:
            k = nbytes(views[0])
            if n >= k:
                n -= k
                views.pop(0)
            else:
                views[0] = memoryview(views[0]).cast("B")[n:]
                n = 0


class McapFile:
    """The MCAP records of one file, written to a :class:`BackgroundSink` as lists of buffers.

    Layout (same as the ``mcap`` writer with CRCs off, minus its copies): magic, header, then schema / channel /
    metadata / attachment records and chunks (each followed by its message indexes) in call order, data end,
    summary (schemas, channels, statistics, chunk / attachment / metadata indexes, summary offsets), footer,
    magic. A chunk holds consecutive messages of one compression and is closed when it exceeds ``chunk_size``
    bytes or the compression changes.
    """

    def __init__(self, sink: BackgroundSink, chunk_size: int, profile: str, library: str):
        self.sink = sink
        self.chunk_size = chunk_size
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._start: Optional[int] = None
        self._end = 0
        self._chunk: Optional[ChunkBuilder] = None
        self._chunk_compression = ""
        self.sink.write_pieces([MAGIC, _record(Header(profile=profile, library=library))])

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self.sink.write_pieces([_record(schema)])
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self.sink.write_pieces([_record(channel)])
        return channel.id

    def add_message(self, channel_id: int, t_ns: int, payload: Sequence[Buffer], compression: str) -> None:
        if self._chunk is not None and compression != self._chunk_compression:
            self.close_chunk()
        if self._chunk is None:
            self._chunk, self._chunk_compression = ChunkBuilder(), compression
        self._chunk.add(channel_id, t_ns, payload)
        if self._chunk.size > self.chunk_size:
            self.close_chunk()

    def add_chunk(self, built: BuiltChunk) -> None:
        """Write a chunk built elsewhere (after closing the open one)."""
        self.close_chunk()
        self._emit_chunk(built)

    def close_chunk(self) -> None:
        if self._chunk is not None and self._chunk.index:
            small = self._chunk.size < MIN_COMPRESSED_CHUNK
            self._emit_chunk(self._chunk.build("" if small else self._chunk_compression))
        self._chunk = None

    def _emit_chunk(self, built: BuiltChunk) -> None:
        offset = self.sink.n_bytes
        self.sink.write_pieces(built.pieces)
        index_start = offset + built.length
        index_offsets = {}
        parts, index_length = [], 0
        for cid, records in built.index.items():  # MessageIndex records, packed here (the mcap record classes are slow)
            index_offsets[cid] = index_start + index_length
            n = 16 * len(records)
            parts.append(_MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + n, cid, n))
            parts.append(struct.pack(f"<{2 * len(records)}Q", *(v for rec in records for v in rec)))
            index_length += 9 + 2 + 4 + n
            self._counts[cid] = self._counts.get(cid, 0) + len(records)
        self.sink.write_pieces([b"".join(parts)])
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=built.start, message_end_time=built.end, chunk_start_offset=offset, chunk_length=built.length,
            message_index_offsets=index_offsets, message_index_length=index_length, compression=built.compression,
            compressed_size=built.compressed_size, uncompressed_size=built.uncompressed_size,
        ))
        self._start = built.start if self._start is None else min(self._start, built.start)
        self._end = max(self._end, built.end)

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        data = _record(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=self.sink.n_bytes, length=len(data), name=name))
        self.sink.write_pieces([data])

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0, create_time: int = 0) -> None:
        rec = _record(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=self.sink.n_bytes, length=len(rec), create_time=create_time, log_time=log_time, data_size=len(data),
            name=name, media_type=media_type,
        ))
        self.sink.write_pieces([rec])

    @property
    def n_messages(self) -> int:
        return sum(self._counts.values())

    def finish(self) -> None:
        """Close the open chunk; write data end, summary, footer and magic."""
        self.close_chunk()
        self.sink.write_pieces([_record(DataEnd(data_section_crc=0))])
        summary_start = self.sink.n_bytes
        sb = RecordBuilder()
        offsets = []
        stats = Statistics(
            message_count=self.n_messages, schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes), metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes), message_start_time=self._start or 0, message_end_time=self._end,
            channel_message_counts=dict(self._counts),
        )
        groups = [
            (Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels), (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        for opcode, records in groups:
            group_start = sb.count
            for r in records:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start, group_length=sb.count - group_start))
        summary_offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=0).write(sb)
        self.sink.write_pieces([sb.end(), MAGIC])


class SceneMcapWriter:
    """Explicit lifecycle: construct (writes the header), ``write_*``, ``finish()`` (writes the index), ``close()``.

    Chunks hold either 'packed' messages (compressed with ``compression``) or 'raw' ones (JPEG / PNG payloads and
    points, never compressed); a chunk is closed whenever the group changes, so callers write each window's packed
    messages, then its raw ones (see the layout's ``chunk_groups``). An Occ3D grid goes in a chunk of its own,
    which :meth:`occupancy_chunk` builds and compresses on the caller's (reader) thread. Chunk CRCs are not
    computed: the whole file's XXH3-128 hash (:attr:`xxh3_128`, computed on a worker thread as bytes are written) is
    recorded in the manifest instead.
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
        if spec["encoding"] == "protobuf":
            name = message_class.DESCRIPTOR.full_name
            assert name == spec["schema"], f"layout says {spec['schema']} for {key}, writer has {name}"
            if name not in self._schema_ids:
                fds = _descriptor_set(message_class)
                self._schema_ids[name] = self._file.register_schema(name=name, encoding="protobuf", data=fds)
            schema_id = self._schema_ids[name]
        else:
            name = spec["schema"]
            if name not in self._schema_ids:
                data = json.dumps(self.layout["sample_json_schema"], sort_keys=True).encode()
                self._schema_ids[name] = self._file.register_schema(name=name, encoding=spec["schema_encoding"], data=data)
            schema_id = self._schema_ids[name]
        cid = self._file.register_channel(topic=topic, message_encoding=spec["encoding"], schema_id=schema_id)
        self._channel_ids[topic] = cid
        return cid

    def _write(self, key: str, topic: str, t_us: int, message: Any) -> None:
        if isinstance(message, (bytes, bytearray)):
            self._write_pieces(key, topic, t_us, None, [bytes(message)])
        else:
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
            out += [b"\x0a", _varint(len(ts) + len(rest)), ts, rest]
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
        pieces = [timestamp_field(t_us), _varint(0x12) + _varint(n), data, tail] if n else [timestamp_field(t_us), tail]
        self._write_pieces(key, topic, t_us, CompressedImage, pieces)

    def write_lidar(self, t_us: int, points: "PackedPoints") -> None:
        """A LIDAR_TOP PointCloud in the sensor frame (:func:`pack_lidar` builds ``points``; data, field 6, not copied)."""
        spec = self.topics["lidar"]
        key = ("lidar", points.stride, tuple(points.fields))
        rest = self._head_rest.get(key)
        if rest is None:  # PointCloud fields 2-5 (frame_id, pose, point_stride, fields): the same for every sweep
            fields = [PackedElementField(name=n, offset=o, type=_NUMERIC[t][0]) for n, o, t in points.fields]
            rest = self._head_rest[key] = PointCloud(frame_id=spec["frame_id"], pose=_identity_pose(), point_stride=points.stride, fields=fields).SerializeToString()
        pieces = [timestamp_field(t_us) + rest] + bytes_field_pieces(_EMPTY, 6, points.data)[1:]
        self._write_pieces("lidar", spec["topic"], t_us, PointCloud, pieces)

    def write_occupancy(self, t_us: int, arrays: dict[str, np.ndarray]) -> None:
        """Occ3D arrays ([x, y, z] uint8) as one VoxelGrid (see :func:`occupancy_payload`)."""
        self.write_occupancy_payload(t_us, occupancy_payload(arrays))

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
                fields=[PackedElementField(name=f["name"], offset=f["offset"], type=_NUMERIC[f["type"]][0]) for f in spec["fields"]],
            ).SerializeToString()
        return [timestamp_field(t_us) + rest] + bytes_field_pieces(_EMPTY, 11, data)[1:]  # data is field 11, the last

    def write_occupancy_payload(self, t_us: int, data: Buffer) -> None:
        """A VoxelGrid whose data is :func:`occupancy_payload`'s bytes; pose = grid origin in the ego frame."""
        self._write_pieces("occupancy", self.topics["occupancy"]["topic"], t_us, VoxelGrid, self._voxel_grid_pieces(t_us, data))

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
            head = b"".join(b.pieces[:-1])
            full = _SCRATCH.buffers["full"]
            assert b.pieces[-1] is data and len(head) <= OCC_PREFIX
            full[OCC_PREFIX - len(head):OCC_PREFIX] = np.frombuffer(head, np.uint8)
            b.pieces = [memoryview(full)[OCC_PREFIX - len(head):]]
        return b.build(compression)

    def write_chunk(self, built: BuiltChunk) -> None:
        self._file.add_chunk(built)

    def write_sample(self, t_us: int, entry: Union[dict, bytes]) -> None:
        """The keyframe entry as a JSON message on /sample (``entry``: a dict, or its ``json.dumps(sort_keys=True)``
        bytes when the caller has them already)."""
        data = entry if isinstance(entry, bytes) else json.dumps(entry, sort_keys=True).encode()
        self._write("sample", self.topics["sample"]["topic"], t_us, data)

    # ------------------------------------------------------------ records
    def add_metadata(self, key: str, values: dict[str, str]) -> None:
        self._file.add_metadata(self.layout["metadata"][key]["name"], {k: str(v) for k, v in values.items()})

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
