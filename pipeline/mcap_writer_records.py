"""MCAP records of one file, built as lists of buffers (payloads are not copied) and written to a sink.

:class:`ChunkBuilder` collects message records into a chunk (:class:`BuiltChunk`, compressed or not);
:class:`McapFile` writes the header, schemas, channels, chunks with their message indexes, metadata,
attachments and the summary, with the format's CRC-32s (``zlib.crc32``, as the ``mcap`` writer computes them):
each chunk's (of its uncompressed records) and the summary's (in the Footer); attachments get theirs from the
``mcap`` record class. The data section CRC (DataEnd) is 0, "not computed", as the ``mcap`` writer leaves it by
default: the chunk CRCs cover every message, and the data section CRC, which only streaming readers check, cost
8 % more ingest CPU (measured side by side on a synthetic world).
"""
from __future__ import annotations

import struct
import threading
import zlib
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import lz4.frame
import zstandard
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

from langocc.pipeline.mcap_writer_sink import BackgroundSink, Buffer, nbytes

ZSTD_LEVEL = 1
"""zstd level of compressed chunks (level 1: the Occ3D grids shrink ~280x at ~1 GB/s; level 3 gains <20 % more)."""
MAGIC = b"\x89MCAP0\r\n"
MIN_COMPRESSED_CHUNK = 64 * 1024
"""Chunks of packed messages smaller than this are written uncompressed: a keyframe window's tf, camera_info and
/sample messages are ~8 kB, which compression would shrink by a few kB at the price of a compressor call on the
writer thread (each call gives up the GIL and waits to get it back: ~0.6 ms per call under load). Occ3D grid
chunks are always compressed."""

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start, end, uncompressed size, uncompressed crc
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the (time, offset) pairs


class _Compressors(threading.local):
    """Per-thread zstd context, reused across chunks (a fresh one per chunk costs more than a packed chunk's
    compression)."""

    zstd: Optional[zstandard.ZstdCompressor] = None


_COMPRESSORS = _Compressors()


def _compress(data: Buffer, compression: str, size: int) -> bytes:
    """One compressed frame of a chunk's records, made by one call into the compressor: the small pieces of a
    packed chunk are joined first (~10 kB; :meth:`ChunkBuilder.build`), so each chunk costs one GIL release and
    re-acquisition, not one per piece (each of those waits for whichever thread holds the GIL; ~0.15-0.6 ms each
    under load). Large payloads reach here as one contiguous piece (see :meth:`SceneMcapWriter.occupancy_chunk`)."""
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
        """The Chunk record (``compression``: "" | "lz4" | "zstd"), its uncompressed CRC = ``zlib.crc32`` of the
        concatenated message records (what readers with CRC validation recompute after decompressing)."""
        if compression:
            data = self.pieces[0] if len(self.pieces) == 1 else b"".join(self.pieces)
            crc = zlib.crc32(data)
            body: list[Buffer] = [_compress(data, compression, self.size)]
            csize = len(body[0])
        else:
            crc = 0
            for p in self.pieces:
                crc = zlib.crc32(p, crc)
            body, csize = list(self.pieces), self.size
        comp = compression.encode()
        head = (
            _CHUNK_HEAD.pack(Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + csize, self.start, self.end, self.size, crc)
            + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", csize)
        )
        return BuiltChunk([head, *body], len(head) + csize, compression, csize, self.size, self.start, self.end, self.index)


def _record(*records: Any) -> bytes:
    rb = RecordBuilder()
    for r in records:
        r.write(rb)
    return rb.end()


class McapFile:
    """The MCAP records of one file, written to a :class:`BackgroundSink` as lists of buffers.

    Layout (same as the ``mcap`` writer with its default CRCs, minus its copies): magic, header, then schema /
    channel / metadata / attachment records and chunks (each followed by its message indexes) in call order, data end,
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
        self.sink.write_pieces([_record(DataEnd(data_section_crc=0))])  # optional in MCAP; see the module docstring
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
        summary = sb.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))  # the summary records and the footer up to its crc field
        self.sink.write_pieces([summary, footer_head, struct.pack("<I", crc), MAGIC])
