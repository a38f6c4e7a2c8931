"""Small file helpers of the cache: atomic writes and checksums."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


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

