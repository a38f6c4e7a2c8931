"""Building training samples on background threads while the model steps (``data.workers``).

A sample's rays, carving labels and teacher targets are numpy work on the CPU (:func:`.batch.build_sample`); built
in the training loop, the accelerator waits for them at every step (the anchors' complaint: CPU-bound ray
generation). :func:`built_ahead` runs the cache stream (:func:`.stream.stream_samples`) on a producer thread that
hands every sample's build to a pool of ``workers`` threads and queues the pending results, in plan order, at most
``ahead`` of them. The training loop takes them in that order. numpy, Arrow and torch release the GIL in their
array work, so threads overlap with it.

Nothing about the samples changes: every sample's randomness is seeded by its own key (the trainer's ``build``), so
the batches are the ones the loop would have built itself, in the same order, and resume and DDP stay exact.
An error, in the stream or in a build, is raised in the training loop at that sample's turn. Leaving the ``with``
block early (a step or time limit) stops the producer, cancels the builds not yet started and waits for the
running ones.
"""
from __future__ import annotations

import queue
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

S = TypeVar("S")

_END = object()


class _Failed:
    """The producer's exception, delivered in the queue at its place in the stream."""

    def __init__(self, error: BaseException):
        self.error = error


@contextmanager
def built_ahead(stream: Callable[[Callable[..., S]], Iterator[S]], build: Callable[..., S], *, workers: int,
                ahead: int) -> Iterator[Iterator[S]]:
    """``with built_ahead(stream, build, workers=W, ahead=A) as samples``: iterate ``stream(build)``'s items.

    ``stream(b)`` must call ``b(*args)`` once per item and yield what it returned, in its own order (as
    :func:`.stream.stream_samples` does with its ``build``). ``workers`` = 0: the plain ``stream(build)``, built in
    the caller's thread. ``workers`` >= 1: ``stream`` runs on a producer thread with ``b`` = submit ``build(*args)``
    to ``workers`` threads; at most ``ahead`` (>= 1) of its items wait for the caller, plus those the stream itself
    holds back (its shuffle buffer).
    """
    if workers <= 0:
        yield stream(build)
        return
    if ahead < 1:
        raise ValueError(f"ahead must be >= 1, got {ahead}")
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="langocc-build")
    pending: queue.Queue = queue.Queue(maxsize=ahead)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                pending.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for future in stream(lambda *args: pool.submit(build, *args)):
                if not put(future):
                    return
            put(_END)
        except BaseException as e:  # delivered to the training loop, which raises it
            put(_Failed(e))

    producer = threading.Thread(target=produce, name="langocc-stream", daemon=True)
    producer.start()

    def consume() -> Iterator[S]:
        while True:
            item = pending.get()
            if item is _END:
                return
            if isinstance(item, _Failed):
                raise item.error
            assert isinstance(item, Future)
            yield item.result()

    try:
        yield consume()
    finally:
        stop.set()
        producer.join()
        pool.shutdown(wait=True, cancel_futures=True)
