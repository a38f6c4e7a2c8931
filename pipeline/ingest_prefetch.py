"""Read a scene's input files ahead of the MCAP writer, one keyframe window at a time."""
from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, Optional

PREFETCH = 3
"""Keyframe windows read ahead of the writer (threads: file reads, libdeflate, cv2, lz4 / zstd and hashing
release the GIL; without threads: the kernel's readahead of those windows' files)."""
LOADED_KINDS = frozenset({"image", "instance_image", "lidar", "occ"})
"""Ops with input files; the others (tf, camera_info, sample) need no loading."""


def prefetch(windows: Iterable[list], load: Callable, lookahead: int, threads: int = 1,
             advise: Optional[Callable[[list], None]] = None) -> Iterator[tuple]:
    """Yield ``(op, load(op))`` in order (None for ops without input files).

    ``threads`` > 0: the loads of up to ``lookahead`` later windows run on a thread pool, one task per window
    (one future per window, not per file: ~30 instead of ~420 hand-offs per 30 keyframes). ``threads`` = 0: each
    window is loaded on the caller's thread, after ``advise`` (kernel readahead) was called on the window
    ``lookahead`` ahead.
    """

    def load_window(ops: list) -> list:
        return [load(op) if op[0] in LOADED_KINDS else None for op in ops]

    if threads == 0:
        ahead: deque = deque()
        for ops in windows:
            if advise is not None:
                advise(ops)
            ahead.append(ops)
            if len(ahead) > lookahead:
                ops0 = ahead.popleft()
                yield from zip(ops0, load_window(ops0))
        while ahead:
            ops0 = ahead.popleft()
            yield from zip(ops0, load_window(ops0))
        return
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ingest-read") as pool:
        pending: deque = deque()
        try:
            for ops in windows:
                pending.append((ops, pool.submit(load_window, ops)))
                while len(pending) > lookahead:
                    ops0, fut0 = pending.popleft()
                    yield from zip(ops0, fut0.result())
            while pending:
                ops0, fut0 = pending.popleft()
                yield from zip(ops0, fut0.result())
        finally:
            for _, fut0 in pending:
                fut0.cancel()
