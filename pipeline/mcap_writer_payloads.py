"""Message payloads of the mcap_topics.v3 layout, serialised as protobuf wire bytes without copying the large ones.

A Foxglove message whose bulk is one bytes field (image data, point data, grid data) is written as the serialised
fields before that field, the field's tag and length, the payload buffer itself and the fields after it: the
concatenation is byte-identical to ``SerializeToString`` of the whole message (protobuf writes known fields in
field-number order; tested). :func:`pack_lidar` and :func:`occupancy_payload` build the point and grid payloads
of the layout (``schemas/mcap_topics.v3.json``).
"""
from __future__ import annotations

import functools
import threading
from dataclasses import dataclass
from typing import Any, Optional

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from google.protobuf.timestamp_pb2 import Timestamp

from langocc.pipeline.mcap_writer_sink import Buffer, nbytes
from langocc.schemas import load_schema

LAYOUT_NAME = "mcap_topics.v3"
NUMERIC = {
    "UINT8": (PackedElementField.UINT8, np.uint8),
    "UINT16": (PackedElementField.UINT16, np.uint16),
    "FLOAT32": (PackedElementField.FLOAT32, np.float32),
}
"""Layout field type name -> (PackedElementField type, numpy dtype)."""
EMPTY = CompressedImage()
"""A message serialising to b"" (the "before" of a payload that follows a cached timestamp field)."""


def layout() -> dict[str, Any]:
    """The topic layout both writer and reader use."""
    return load_schema(LAYOUT_NAME)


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
    return b"\x0a" + varint(len(body)) + body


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
            size = np.dtype(NUMERIC[f["type"]][1]).itemsize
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
        "formats": [np.dtype((np.uint8, stride))] + [np.dtype(NUMERIC[t][1]).newbyteorder("<") for _, _, t in fields[len(base):]],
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


def occupancy_payload(arrays: dict[str, np.ndarray], reuse: bool = False) -> memoryview:
    """VoxelGrid data of Occ3D arrays ([x, y, z] uint8 each), layout v2: cells of interleaved fields, x reversed.

    ``data[(((X - 1 - x) * Y + y) * Z + z) * cell_stride + offset(field)] = arrays[field][x, y, z]``: the arrays
    keep their own memory order (Foxglove's columns / rows / slices are Occ3D's z / y / -x, and the grid's pose
    rotates them into place, see the layout), so building it is one interleave (cv2.merge) and one reversal of
    the X slabs (cv2.flip), ~3x cheaper than layout v1's transpose to [z, y, x]. ``reuse``: build in this thread's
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


def scratch_record(head: bytes, data: memoryview) -> memoryview:
    """``head`` followed by ``data`` as one contiguous buffer, where ``data`` is this thread's scratch grid from
    ``occupancy_payload(..., reuse=True)``: ``head`` is copied into the free bytes in front of it, the payload is
    not copied."""
    full = _SCRATCH.buffers["full"]
    assert len(head) <= OCC_PREFIX
    full[OCC_PREFIX - len(head):OCC_PREFIX] = np.frombuffer(head, np.uint8)
    return memoryview(full)[OCC_PREFIX - len(head):]


# ---------------------------------------------------------------------------- protobuf wire format
def varint(n: int) -> bytes:
    """protobuf base-128 varint of a non-negative integer."""
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def bytes_field_pieces(before: Any, field_number: int, payload: Buffer, after: Optional[Any] = None) -> list[Buffer]:
    """A protobuf message as buffers: ``before`` (the fields numbered below ``field_number``) serialised, the
    bytes field's tag and length, ``payload`` itself (not copied), ``after`` (the higher-numbered fields).

    protobuf serialises known fields in field-number order, so the concatenation equals ``SerializeToString``
    of the whole message (tested); an empty payload is omitted as proto3 does.
    """
    pieces: list[Buffer] = [before.SerializeToString()]
    n = nbytes(payload)
    if n:
        pieces += [varint((field_number << 3) | 2) + varint(n), payload]
    if after is not None:
        pieces.append(after.SerializeToString())
    return pieces
