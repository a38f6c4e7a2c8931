"""Locks of an output folder shared by the stages that write one (ingest, extract-features).

* :func:`locked`: a blocking exclusive ``flock`` held for a short step (merging a manifest, preparing a folder);
* :class:`RunLock`: a non-blocking exclusive ``flock`` held for a whole run; the lock file holds the holder's pid.
  A second run is refused with :class:`FolderInUseError` naming the folder and that pid. The kernel drops a
  ``flock`` when its holder dies, so the lock of a killed run (a file naming a dead pid) is simply taken over;
* :func:`share_lock`: the :class:`RunLock` of one share of a stage's scenes (``--num-shards``/``--shard-index``):
  runs of other shares of the same split write into the folder side by side;
* :func:`remove_stale_temp_files`: deletes ``<name>.tmp-<pid>`` files whose writing process is not alive.
"""
from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import re
from pathlib import Path
from typing import Iterator, Union

from langocc.errors import LangOccError

log = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]


class FolderInUseError(LangOccError):
    """Another live run holds the output folder's lock."""


@contextlib.contextmanager
def locked(lock_path: PathLike) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_path`` (created) for the ``with`` block; waits for other holders."""
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


class RunLock:
    """``with RunLock(folder, name, what):`` holds ``folder/name`` exclusively for a run, or raises
    :class:`FolderInUseError` at once (``"<folder>: in use by <what> (pid N) ..."``).

    Re-entrant within one process (a command may take it before building its stage, and the stage again).
    """

    _held: dict[str, list] = {}  # lock path -> [fd, depth], locks of this process

    def __init__(self, folder: PathLike, name: str, what: str):
        self.folder = Path(folder)
        self.path = self.folder / name
        self.what = what

    def __enter__(self) -> "RunLock":
        key = str(self.path.resolve())
        if key in self._held:
            self._held[key][1] += 1
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise FolderInUseError(f"{self.folder}: in use by another {self.what}: pid {holder} holds "
                                   f"{self.path.name}; wait for it to finish or write to another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._held[key] = [fd, 1]
        return self

    def __exit__(self, *exc) -> None:
        key = str(self.path.resolve())
        entry = self._held[key]
        entry[1] -= 1
        if entry[1] == 0:
            del self._held[key]
            os.close(entry[0])  # releases the flock; the file stays (unlinking a lock file races with openers)


def holder_of(lock_path: PathLike) -> str | None:
    """The pid recorded in a lock file that a live process holds, else None (no file, or nobody holds it)."""
    try:
        fd = os.open(lock_path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def share_lock(folder: PathLike, stage: str, num_shards: int, shard_index: int) -> Iterator[None]:
    """Hold ``folder/.lock.<stage>.shard<i>-of-<n>`` for a run of share i of n; :class:`FolderInUseError` while
    another run of that share, or a run of another split (other n, overlapping scenes), holds the folder."""
    name = f".lock.{stage}.shard{shard_index}-of-{num_shards}"
    with RunLock(folder, name, f"`langocc {stage}` run (share {shard_index} of {num_shards})"):
        pattern = re.compile(rf"\.lock\.{re.escape(stage)}\.shard(\d+)-of-(\d+)")
        for other in sorted(Path(folder).glob(f".lock.{stage}.shard*-of-*")):
            m = pattern.fullmatch(other.name)
            if m is None or int(m.group(2)) == num_shards:
                continue
            holder = holder_of(other)
            if holder is not None:
                raise FolderInUseError(f"{folder}: in use by a `langocc {stage}` run of another split (pid "
                                       f"{holder}, share {m.group(1)} of {m.group(2)}); wait for it to finish or "
                                       "use the same --num-shards")
        yield


def pid_alive(pid: int) -> bool:
    """Whether a process of this pid exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temp_files(out_path: PathLike) -> None:
    """Delete ``<out_path>.tmp-<pid>`` files whose writing process is not alive (a live writer's file is kept)."""
    folder, name = os.path.split(os.fspath(out_path))
    for entry in os.listdir(folder or "."):
        if not entry.startswith(name + ".tmp-"):
            continue
        pid = entry.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            log.info("removing %s (left by an interrupted run)", entry)
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(folder, entry))
