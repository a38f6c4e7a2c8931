"""Integrity checks of a scene MCAP before and while it is read: every byte the reader uses is covered by a CRC.

What the reader uses and what covers it (the CRCs are those of the format, ``zlib.crc32``, see the layout's
``crcs``):

* the trailing magic and the Footer record: opcode and length checked, ``summary_crc`` over the summary section
  and the footer up to the crc field (:func:`read_footer`);
* the summary (schemas, channels, statistics, chunk / metadata / attachment indexes): ``summary_crc``;
* each chunk record's framing (opcode, record length, sizes, compression; :func:`check_chunk_headers`): compared
  with its ChunkIndex in the summary, so the ``mcap`` reader never reads a corrupt length; its content: the chunk's
  ``uncompressed_crc``, checked by ``mcap.reader`` (``validate_crcs=True``) after decompressing, required non-zero
  in files whose layout says CRCs are written;
* metadata records (:func:`read_metadata`): framing against the MetadataIndex, content against the record's own
  ``crc32`` key (MCAP gives metadata no CRC field);
* attachment records (:func:`read_attachments`): framing against the AttachmentIndex and the record's CRC.

The bytes the reader never uses (header, schema / channel records repeated in the data section, message
indexes, DataEnd) cannot change what it returns. Every failure raises :class:`~langocc.errors.DataError` naming
the file.
"""
from __future__ import annotations

import io
import json
import struct
import zlib
from typing import IO, Optional

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Metadata
from mcap.summary import Summary

from langocc.errors import DataError

MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode, record length (20), summary start, summary offset start, summary crc
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, uncompressed size, crc, compression length


def read_footer(f: IO[bytes], path: str) -> int:
    """Check both magics, the Footer record and (when non-zero) its summary CRC; returns the summary CRC."""
    f.seek(0, io.SEEK_END)
    size = f.tell()
    if size < 2 * len(MAGIC) + _FOOTER.size:
        raise DataError(f"unreadable MCAP {path}: {size} bytes, too short for an MCAP file (truncated?)")
    f.seek(0)
    head = f.read(len(MAGIC))
    f.seek(size - len(MAGIC) - _FOOTER.size)
    tail = f.read(_FOOTER.size + len(MAGIC))
    if head != MAGIC or tail[-len(MAGIC):] != MAGIC:
        raise DataError(f"unreadable MCAP {path}: no MCAP magic at its {'start' if head != MAGIC else 'end'} (truncated or not an MCAP)")
    opcode, length, summary_start, _, crc = _FOOTER.unpack(tail[:_FOOTER.size])
    if opcode != Opcode.FOOTER or length != _FOOTER.size - 9:
        raise DataError(f"unreadable MCAP {path}: malformed footer record (opcode {opcode}, length {length})")
    footer_start = size - len(MAGIC) - _FOOTER.size
    if crc:
        start = summary_start or footer_start
        if not len(MAGIC) <= start <= footer_start:
            raise DataError(f"unreadable MCAP {path}: footer points at summary offset {summary_start} outside the file")
        f.seek(start)
        if zlib.crc32(f.read(footer_start + _FOOTER.size - 4 - start)) != crc:
            raise DataError(f"corrupt MCAP {path}: summary CRC mismatch (the file was changed after it was written)")
    return crc


def check_chunk_headers(f: IO[bytes], summary: Summary, path: str, require_crcs: bool) -> None:
    """Each chunk record's opcode, length, sizes and compression equal its ChunkIndex's (and, with
    ``require_crcs``, its uncompressed CRC is not 0)."""
    for ci in summary.chunk_indexes:
        f.seek(ci.chunk_start_offset)
        head = f.read(_CHUNK_HEAD.size)
        if len(head) < _CHUNK_HEAD.size:
            raise DataError(f"unreadable MCAP {path}: chunk at offset {ci.chunk_start_offset} lies past the end of the file")
        opcode, length, _, _, usize, crc, clen = _CHUNK_HEAD.unpack(head)
        expected_comp = ci.compression.encode()
        comp = f.read(clen) if clen == len(expected_comp) else None
        records_len = struct.unpack("<Q", f.read(8).ljust(8, b"\0"))[0]
        if (opcode, length + 9, usize, comp, records_len) != (
                Opcode.CHUNK, ci.chunk_length, ci.uncompressed_size, expected_comp, ci.compressed_size):
            raise DataError(f"corrupt MCAP {path}: chunk at offset {ci.chunk_start_offset} does not match its index")
        if require_crcs and crc == 0:
            raise DataError(f"corrupt MCAP {path}: chunk at offset {ci.chunk_start_offset} has no CRC")


def _record(f: IO[bytes], offset: int, length: int, opcode: int, what: str, path: str) -> bytes:
    """The bytes of the record an index points at, after checking its opcode and length field."""
    f.seek(offset)
    raw = f.read(length)
    if len(raw) != length or length < 9 or raw[0] != opcode or struct.unpack_from("<Q", raw, 1)[0] != length - 9:
        raise DataError(f"corrupt MCAP {path}: the {what} record at offset {offset} does not match its index")
    return raw


def metadata_crc32(values: dict[str, str]) -> int:
    """CRC-32 of a metadata record: ``zlib.crc32(json.dumps(values without "crc32", sort_keys=True,
    separators=(",", ":")).encode())`` (MCAP metadata records have no CRC field of their own)."""
    body = {k: v for k, v in values.items() if k != "crc32"}
    return zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def read_metadata(f: IO[bytes], summary: Summary, path: str) -> tuple[dict[str, dict[str, str]], list[str]]:
    """(name -> values of every metadata record, names of the records without a ``crc32`` key). A record's
    ``crc32`` must equal :func:`metadata_crc32` of its values; the key is removed from the result."""
    out: dict[str, dict[str, str]] = {}
    unsigned = []
    for mi in summary.metadata_indexes:
        raw = _record(f, mi.offset, mi.length, Opcode.METADATA, "metadata", path)
        record = Metadata.read(ReadDataStream(io.BytesIO(raw[9:])))
        values = dict(record.metadata)
        stored: Optional[str] = values.pop("crc32", None)
        if stored is None:
            unsigned.append(record.name)
        elif stored != str(metadata_crc32(values)):
            raise DataError(f"corrupt MCAP {path}: metadata record {record.name!r} CRC mismatch")
        out[record.name] = values
    return out, unsigned


def read_attachments(f: IO[bytes], summary: Summary, path: str) -> dict[str, bytes]:
    """name -> data of every attachment, each checked against its index and its CRC (when not 0)."""
    out = {}
    for ai in summary.attachment_indexes:
        raw = _record(f, ai.offset, ai.length, Opcode.ATTACHMENT, "attachment", path)
        crc = struct.unpack_from("<I", raw, len(raw) - 4)[0]
        if crc and zlib.crc32(memoryview(raw)[9:-4]) != crc:
            raise DataError(f"corrupt MCAP {path}: attachment {ai.name!r} CRC mismatch")
        record = Attachment.read(ReadDataStream(io.BytesIO(raw[9:])))
        out[record.name] = record.data
    return out
