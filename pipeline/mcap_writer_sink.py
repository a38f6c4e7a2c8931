"""The byte stream of one MCAP file: buffers written in order on a worker thread and hashed (XXH3-128) as they go.

Callers hand over lists of buffers (bytes, bytearray or memoryview; payloads are not copied); the worker writes
each list with one ``writev`` and feeds it to the digest.
"""
from __future__ import annotations

import io
import os
import queue
import threading
from typing import IO, Optional, Sequence, Union

import xxhash

Buffer = Union[bytes, bytearray, memoryview]


def nbytes(buf: Buffer) -> int:
    """Length in bytes of a buffer."""
    return buf.nbytes if isinstance(buf, memoryview) else len(buf)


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
