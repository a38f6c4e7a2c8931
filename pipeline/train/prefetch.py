"""Building training samples in worker processes while the model steps (``data.workers``).

A sample's rays, carving labels and teacher targets are numpy / torch work on the CPU
(:func:`.batch.build_sample`); built in the training loop, the accelerator waits for them at every step (CPU-bound
ray generation). :func:`planned_samples` hands them to ``torch.utils.data.DataLoader``
worker processes instead. Worker ``w`` of ``W`` streams the cache itself and builds the planned samples
``w, w + W, w + 2W, ...`` of the epoch (:func:`worker_share`); the DataLoader takes one sample from each worker in
turn, which restores the plan's order. Each worker keeps up to ``ceil(prefetch / W)`` samples ready.

Nothing about the samples changes: every sample's randomness is seeded by its own key (the trainer's ``build``), so
the batches are the ones the loop would have built itself, in the same order, and resume and DDP stay exact (the
DataLoader draws its worker seeds from a generator of its own, not from torch's global random state). A data
error (:class:`langocc.errors.LangOccError`) in a worker is raised in the training loop at that sample's turn,
unchanged (one line). Leaving the ``with`` block early (a step or time limit) shuts the workers down.

The workers are forked (they inherit the open cache, the reducer and ``build``; nothing is pickled on the way in),
so ``data.workers`` > 0 needs the ``fork`` start method (Linux). The DataLoader runs torch on one thread in each
worker. Each worker reads every scene that holds one of its samples: the cache is read ``W`` times per epoch, the
samples are built once.
"""
from __future__ import annotations

import dataclasses
import math
import multiprocessing
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator

import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from langocc.errors import ConfigError, LangOccError

from .stream import EpochPlan, SampleKey, stream_samples


def worker_share(plan: EpochPlan, skip: int, worker: int, workers: int) -> EpochPlan:
    """The part of ``plan`` (after its first ``skip`` samples) that worker ``worker`` of ``workers`` builds: samples
    ``skip + worker + k * workers``, k = 0, 1, ...; taking one from each worker in turn gives ``plan.samples[skip:]``."""
    return dataclasses.replace(plan, samples=list(plan.samples[skip:][worker::workers]))


class _Failed:
    """A worker's data error, delivered in the sample stream at its place."""

    def __init__(self, error: LangOccError):
        self.error = error


class _WorkerSamples(IterableDataset):
    """The samples of one epoch plan, each DataLoader worker building its :func:`worker_share`."""

    def __init__(self, plan: EpochPlan, iter_keyframes: Callable[[str], Iterable], build: Callable, horizon: int,
                 skip: int):
        self.plan, self.iter_keyframes, self.build, self.horizon, self.skip = plan, iter_keyframes, build, horizon, skip

    def __iter__(self):
        info = get_worker_info()
        w, n = (0, 1) if info is None else (info.id, info.num_workers)
        share = worker_share(self.plan, self.skip, w, n)
        try:
            yield from stream_samples(share, self.iter_keyframes, self.build, self.horizon)
        except LangOccError as e:  # raised in the training loop, as its own one-line error
            yield _Failed(e)


def _as_is(sample):
    return sample


@contextmanager
def planned_samples(plan: EpochPlan, iter_keyframes: Callable[[str], Iterable], build: Callable[[SampleKey, list], object],
                    horizon: int, *, skip: int = 0, workers: int = 0, prefetch: int = 8) -> Iterator[Iterator]:
    """``with planned_samples(plan, ...) as samples``: ``build(key, window)`` for ``plan.samples[skip:]``, in order.

    ``workers`` = 0: :func:`.stream.stream_samples` in the caller's process. ``workers`` >= 1: that many forked
    DataLoader workers (module docstring), each ``ceil(prefetch / workers)`` samples ahead.
    """
    if workers <= 0:
        yield stream_samples(plan, iter_keyframes, build, horizon, skip=skip)
        return
    if prefetch < 1:
        raise ValueError(f"prefetch must be >= 1, got {prefetch}")
    if "fork" not in multiprocessing.get_all_start_methods():
        raise ConfigError("data.workers > 0 needs the fork start method (Linux); set data.workers=0")
    loader = DataLoader(_WorkerSamples(plan, iter_keyframes, build, horizon, skip), batch_size=None,
                        num_workers=workers, collate_fn=_as_is, prefetch_factor=math.ceil(prefetch / workers),
                        multiprocessing_context="fork",
                        generator=torch.Generator().manual_seed(0))  # its worker seeds; not from torch's global RNG
    it = iter(loader)

    def samples() -> Iterator:
        for item in it:
            if isinstance(item, _Failed):
                raise item.error
            yield item

    try:
        yield samples()
    finally:
        shutdown = getattr(it, "_shutdown_workers", None)  # what the iterator's __del__ does; now, not at gc
        if shutdown is not None:
            shutdown()
