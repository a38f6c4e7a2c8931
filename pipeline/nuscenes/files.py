"""Read the per-sample files of a dataroot as raw bytes, with cheap integrity checks (DataError naming the file).

Nothing here decodes an image: JPEG / PNG bytes are checked by their markers and passed through unchanged.
"""
from __future__ import annotations

import functools
import io
import os
import struct
import zipfile
import zlib

import deflate
import numpy as np

from langocc.errors import DataError

JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
LIDAR_POINT_DIMS = 5  # x, y, z, intensity, ring (float32)
OCC3D_SHAPE = (200, 200, 16)
OCC3D_KEYS = ("semantics", "mask_lidar", "mask_camera")


def read_bytes(path: str, what: str) -> bytes:
    """The whole file, in as few system calls as possible (open, fstat, one read, close: each gives up the GIL,
    and Python's buffered ``open().read()`` makes seven)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        try:
            size = os.fstat(fd).st_size
            data = os.read(fd, size + 1)  # one byte more: a file that grew after the stat is still read whole
            if len(data) > size:
                data += _read_rest(fd)
            elif len(data) < size:  # short read (or the file shrank): read on to EOF
                data += _read_rest(fd)
            return data
        finally:
            os.close(fd)
    except FileNotFoundError:
        raise DataError(f"missing {what} {path}") from None
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc}") from None


def _read_rest(fd: int) -> bytes:
    parts = []
    while True:
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            return b"".join(parts)
        parts.append(chunk)


def check_jpeg(data: bytes, path: str) -> None:
    """A JPEG starts with SOI (FF D8) and ends with EOI (FF D9), trailing NUL padding allowed."""
    if len(data) < 4 or not data.startswith(JPEG_SOI):
        raise DataError(f"not a JPEG (no SOI marker): {path}")
    if not data.rstrip(b"\x00").endswith(JPEG_EOI):
        raise DataError(f"truncated JPEG (no EOI marker at the end): {path}")


def read_jpeg(path: str) -> bytes:
    data = read_bytes(path, "camera image")
    check_jpeg(data, path)
    return data


def read_png(path: str) -> bytes:
    """PNG bytes, checked by signature and final IEND chunk."""
    data = read_bytes(path, "instance image")
    if not data.startswith(PNG_SIGNATURE):
        raise DataError(f"not a PNG (bad signature): {path}")
    if not data.endswith(PNG_IEND):
        raise DataError(f"truncated PNG (no IEND chunk at the end): {path}")
    return data


def read_lidar_bin(path: str) -> bytes:
    """nuScenes .pcd.bin bytes: float32 (N, 5) x, y, z, intensity, ring."""
    data = read_bytes(path, "LiDAR sweep")
    if len(data) % (4 * LIDAR_POINT_DIMS):
        raise DataError(f"truncated LiDAR sweep {path}: {len(data)} bytes is not a multiple of {4 * LIDAR_POINT_DIMS}")
    return data


def read_occ3d(path: str) -> tuple[bytes, dict[str, np.ndarray]]:
    """Raw bytes and arrays (semantics, mask_lidar, mask_camera as uint8 (200, 200, 16)) of an Occ3D labels.npz."""
    data = read_bytes(path, "Occ3D labels")
    try:
        arrays = _npz_arrays(data, OCC3D_KEYS)
    except KeyError as exc:
        raise DataError(f"Occ3D labels {path} lack array {exc}") from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error, struct.error) as exc:
        raise DataError(f"malformed Occ3D labels {path}: {exc}") from None
    for k, a in arrays.items():
        if a.shape != OCC3D_SHAPE:
            raise DataError(f"Occ3D labels {path}: {k} has shape {a.shape}, expected {OCC3D_SHAPE}")
        arrays[k] = a.astype(np.uint8, copy=False)
    return data, arrays


def _npz_arrays(data: bytes, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Arrays of an .npz held in memory, each member inflated in one libdeflate call into a buffer of the size
    the zip records (about 2x faster than zlib, 4x faster than np.load).

    The zip central directory gives each member's offset and compressed size; the member's .npy header gives
    dtype and shape (parsed once per distinct header); the array is a read-only view of the inflated bytes.
    Anything but stored / deflated members falls back to np.load.
    """
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        infos = {i.filename: i for i in zf.infolist()}
    out = {}
    for key in keys:
        info = infos[key + ".npy"] if key + ".npy" in infos else infos[key]
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or info.flag_bits & 0x1:
            with np.load(io.BytesIO(data)) as npz:
                return {k: np.asarray(npz[k]) for k in keys}
        off = info.header_offset
        if data[off : off + 4] != b"PK\x03\x04":
            raise zipfile.BadZipFile(f"bad local header of member {info.filename}")
        name_len, extra_len = struct.unpack_from("<HH", data, off + 26)
        start = off + 30 + name_len + extra_len
        member = data[start : start + info.compress_size]
        if info.compress_type == zipfile.ZIP_DEFLATED:
            try:  # raises when the stream does not inflate to exactly file_size bytes
                raw = deflate.deflate_decompress(member, info.file_size) if info.file_size else b""
            except deflate.DeflateError as exc:
                raise ValueError(f"member {info.filename} does not inflate to the {info.file_size} bytes the zip records: {exc}") from None
        else:
            raw = member
        if len(raw) != info.file_size:
            raise ValueError(f"member {info.filename} holds {len(raw)} bytes, the zip says {info.file_size}")
        shape, fortran, dtype, offset = _npy_header(bytes(raw[:_npy_header_size(raw)]))
        arr = np.frombuffer(raw, dtype=dtype, offset=offset)
        out[key] = arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)
    return out


def _npy_header_size(raw) -> int:
    """Bytes of the .npy header at the start of ``raw`` (magic, version, header length, header)."""
    if len(raw) < 10 or bytes(raw[:6]) != b"\x93NUMPY":
        raise ValueError("not an .npy member (bad magic)")
    if raw[6] == 1:
        return 10 + struct.unpack_from("<H", raw, 8)[0]
    if len(raw) < 12:
        raise ValueError("truncated .npy header")
    return 12 + struct.unpack_from("<I", raw, 8)[0]


@functools.lru_cache(maxsize=256)
def _npy_header(head: bytes) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, data offset) of an .npy header (numpy parses it with ast.literal_eval,
    ~0.1 ms; every labels.npz member of a dataset has one of a few headers, so they are parsed once)."""
    f = io.BytesIO(head)
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    return shape, fortran, dtype, f.tell()


def file_stat(path: str) -> tuple[int, int]:
    """(size in bytes, mtime in ns) of a file; DataError when it is missing."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise DataError(f"missing file {path}") from None
    return st.st_size, st.st_mtime_ns
