"""Small file helpers of the cache: atomic writes and checksums."""
from __future__ import annotations

import hashlib
import json
import logging
import mmap
import os
from pathlib import Path
from typing import Optional

import xxhash

from langocc.errors import DataError

log = logging.getLogger(__name__)


def tmp_name(path: Path) -> Path:
    """``<name>.tmp-<pid>``: where a file is written before ``os.replace`` puts it in place."""
    return path.with_name(f"{path.name}.tmp-{os.getpid()}")


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON to a temp name, fsync, then ``os.replace``."""
    tmp = tmp_name(path)
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: Path, what: str) -> dict:
    """A JSON object from a file; DataError naming the file when it is unreadable or not a JSON object."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise DataError(f"{path}: unreadable {what} ({exc})") from None
    if not isinstance(obj, dict):
        raise DataError(f"{path}: unreadable {what} (not a JSON object)")
    return obj


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def xxh3_file(path: Path) -> str:
    """Hex xxh3_128 of a file's bytes (hashed through a read-only memory map: no copy; ~0.1 ms per MB)."""
    with open(path, "rb") as f:
        if os.fstat(f.fileno()).st_size == 0:
            return xxhash.xxh3_128_hexdigest(b"")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return xxhash.xxh3_128_hexdigest(m)


def file_checksums(path: Path) -> dict:
    """``{"bytes", "sha256", "xxh3_128"}`` of a file, as the sidecars and the manifest record them."""
    return {"bytes": Path(path).stat().st_size, "sha256": sha256_file(path), "xxh3_128": xxh3_file(path)}


def json_checksum(obj: dict) -> str:
    """xxh3_128 of a JSON object's keys other than ``checksum``, dumped with sorted keys and separators (",", ":")
    (recomputed from the parsed file, so any changed value is detected)."""
    body = {k: v for k, v in obj.items() if k != "checksum"}
    return xxhash.xxh3_128_hexdigest(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def with_checksum(obj: dict) -> dict:
    """``obj`` plus ``"checksum": {"xxh3_128": json_checksum(obj)}``."""
    return {**obj, "checksum": {"xxh3_128": json_checksum(obj)}}


def checksum_ok(obj: dict) -> bool:
    """Whether a JSON object's ``checksum`` (where it has one) matches its content."""
    return "checksum" not in obj or obj["checksum"] == {"xxh3_128": json_checksum(obj)}


def check_file(path: Path, record: dict, against: str = "manifest.json") -> None:
    """DataError naming the file unless its bytes match the record's ``xxh3_128`` (or its ``sha256`` where the
    record has no ``xxh3_128``) and ``bytes``; ``against`` names the record's file in the message."""
    try:
        size = Path(path).stat().st_size
        if "bytes" in record and size != record["bytes"]:
            raise DataError(f"{path}: {size} bytes, {against} says {record['bytes']} (file changed or "
                            "truncated); re-extract it")
        if "xxh3_128" in record:
            ok = xxh3_file(path) == record["xxh3_128"]
        elif "sha256" in record:
            ok = sha256_file(path) == record["sha256"]
        else:
            raise DataError(f"{path}: {against} records no checksum for it")
    except OSError as exc:
        raise DataError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if not ok:
        raise DataError(f"{path}: checksum differs from {against} (file corrupt or changed); re-extract it")


def json_or_none(path: Path):
    """A file's JSON content, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def checked_record(path: Path, side: Path) -> Optional[dict]:
    """The sidecar ``side`` of ``path`` when it is intact (its own checksum) and ``path``'s bytes match it, else
    None (logged: the writer then writes the file again)."""
    if not (path.is_file() and side.is_file()):
        return None
    rec = json_or_none(side)
    try:
        if not isinstance(rec, dict) or not checksum_ok(rec):
            raise DataError(f"{side}: unreadable or corrupt sidecar")
        check_file(path, rec, against=side.name)
    except DataError as exc:
        log.warning("%s; it is written again", exc)
        return None
    return rec
