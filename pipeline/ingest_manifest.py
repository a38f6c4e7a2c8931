"""The ingest output folder's bookkeeping: ``manifest.json`` (merged under a file lock, written atomically) and the
step that makes a written scene final (fsync, rename into place, manifest entry), on a background thread.

The manifest lists every finished scene: ``{"schema", "dataroot_version", "scenes": {name: entry}}``, one line
per scene, ordered by the scenes' ``order`` in scene.json; shards writing into one folder share it.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator

from langocc.errors import DataError
from langocc.pipeline.locks import locked, remove_stale_temp_files
from langocc.pipeline.mcap_writer import LAYOUT_NAME

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"

__all__ = ["MANIFEST", "Finisher", "finish_scene", "read_manifest", "remove_stale_temp_files", "update_manifest"]


def read_manifest(out_dir: str) -> dict:
    """The manifest of an MCAP folder ({} when there is none yet)."""
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.isfile(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"malformed manifest {path}: {exc}; delete it to re-ingest") from None


def _manifest_text(schema: str, version: str, scenes: dict) -> str:
    """manifest.json with one line per scene (json.dump with indent falls back to the pure-Python encoder, whose
    cost grows with the scene count on every update)."""
    lines = ",\n".join(f"  {json.dumps(name)}: {json.dumps(entry)}" for name, entry in scenes.items())
    return f'{{"schema": {json.dumps(schema)}, "dataroot_version": {json.dumps(version)}, "scenes": {{\n{lines}\n}}}}\n'


def update_manifest(out_dir: str, scene_name: str, entry: dict, version: str) -> None:
    """Merge one scene's entry into manifest.json under a file lock (shards may share out_dir), atomically."""
    path = os.path.join(out_dir, MANIFEST)
    with locked(os.path.join(out_dir, ".manifest.lock")):
        manifest = read_manifest(out_dir) or {}
        scenes = dict(manifest.get("scenes", {}))
        scenes[scene_name] = entry
        ordered = dict(sorted(scenes.items(), key=lambda kv: (kv[1].get("order", 0), kv[0])))
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            f.write(_manifest_text(LAYOUT_NAME, version, ordered))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


def finish_scene(tmp_path: str, out_path: str, out_dir: str, entry: dict, version: str) -> None:
    """fsync the finished temp file, rename it into place, merge its manifest entry (the temp file is removed
    when any step fails)."""
    try:
        fd = os.open(tmp_path, os.O_RDONLY)
        try:
            os.fsync(fd)  # fsync flushes the file's pages whichever descriptor asks
        finally:
            os.close(fd)
        os.replace(tmp_path, out_path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp_path)
        raise
    update_manifest(out_dir, entry["file"].rsplit(".mcap", 1)[0], entry, version)
    log.info("wrote %s (%d keyframes, %.1f MB)", out_path, entry["n_keyframes"], entry["bytes"] / 1e6)


class Finisher:
    """Finishes written scenes (:func:`finish_scene`: fsync, rename, manifest) on one background thread, in
    order, while the caller writes the next scene (an fsync waits ~15-35 ms for the disk per scene; the manifest's
    as long again). Results come out of :meth:`finished` in the order they were added, each once its scene is
    final. Leaving the ``with`` block waits for every submitted scene, so scenes written before an error stay
    listed; the first error of a finishing step is raised by :meth:`finished` (or on leaving, when nothing else
    is being raised)."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ingest-finish")
        self._queue: deque = deque()  # (result, Future or None)

    def submit(self, result: Any, finish: Callable[[], None]) -> None:
        """Queue a written scene's result with its finishing step."""
        self._queue.append((result, self._pool.submit(finish)))

    def add(self, result: Any) -> None:
        """Queue the result of :meth:`Ingest.ingest_scene` (a no-op for one queued by :meth:`submit`)."""
        if not self._queue or self._queue[-1][0] is not result:
            self._queue.append((result, None))

    def finished(self, wait: bool = False) -> Iterator[Any]:
        while self._queue and (wait or self._queue[0][1] is None or self._queue[0][1].done()):
            result, fut = self._queue.popleft()
            if fut is not None:
                fut.result()
            yield result

    def settled(self) -> Iterator[Any]:
        """After an error: the queued results whose finishing step succeeds, in order, up to the first one that
        fails (its error is dropped: the caller raises the error that stopped it)."""
        while self._queue:
            result, fut = self._queue.popleft()
            if fut is not None and fut.exception() is not None:
                self._queue.clear()
                return
            yield result

    def __enter__(self) -> "Finisher":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._pool.shutdown(wait=True)
        if exc_type is None:
            for _, fut in self._queue:
                if fut is not None:
                    fut.result()
