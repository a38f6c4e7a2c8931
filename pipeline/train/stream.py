"""Scene-by-scene streaming of the feature cache with a temporal window and a cross-scene shuffle buffer.

Why this shape: a training sample at keyframe t needs the cached cameras of keyframes t-H..t+H. Reading those per
sample would read every camera row 2H+1 times per epoch. Instead each scene is streamed once, in time order,
through a window buffer of at most 2H+1 keyframes (:func:`temporal_windows`); every sample is built the moment its
window is complete and then waits in a bounded cross-scene shuffle buffer until its turn.

The order in which samples leave the shuffle buffer is decided up front from the scene list alone
(:func:`plan_epoch`): a pure function of (scene names and lengths, seed, epoch, rank, world size). The stream
(:func:`stream_samples`) then *realises* that plan. This makes three things simple:

* determinism: the same seed gives the same batches, independent of timing;
* exact resume: skip the first ``k`` planned samples without building them (their keyframes are still read when
  a later sample needs them, scenes whose samples are all done are not read at all);
* DDP: every rank plans the same epoch, takes its own scenes, and all ranks run the same number of steps.

Memory: the window holds <= 2H+1 keyframes of one scene; the buffer holds <= ``shuffle_buffer`` built samples
(each: the keyframe's 6 images and ``rays_per_sample`` rays). Neither grows with the dataset.
"""
from __future__ import annotations

import collections
import zlib
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Optional, Sequence, TypeVar

import numpy as np

from langocc.errors import DataError

K = TypeVar("K")


@dataclass(frozen=True, order=True)
class SampleKey:
    """Identifies one training sample: the keyframe ``index`` of scene ``scene_name``."""

    scene_name: str
    index: int


@dataclass(frozen=True)
class SceneLength:
    """What the planner needs to know about a scene (``FeatureCache.scenes()`` entries have these fields)."""

    scene_name: str
    n_keyframes: int


@dataclass
class EpochPlan:
    """The samples one rank sees in one epoch, in the order it trains on them.

    ``scene_order``: scenes this rank streams, in streaming order. ``samples``: emission order of the shuffle
    buffer, truncated to ``n_steps * batch_size`` (equal on all ranks). ``n_steps``: optimiser steps this epoch.
    """

    epoch: int
    scene_order: list[str]
    samples: list[SampleKey]
    n_steps: int
    batch_size: int

    def batch_keys(self, step_in_epoch: int) -> list[SampleKey]:
        b = self.batch_size
        return self.samples[step_in_epoch * b : (step_in_epoch + 1) * b]


def derive_seed(*parts: object) -> int:
    """A 63-bit seed from any mix of ints and strings (stable across processes and Python versions).

    Strings enter through CRC32, so the value never depends on ``PYTHONHASHSEED``.
    """
    words = [int(p) if isinstance(p, (int, np.integer)) else zlib.crc32(str(p).encode()) for p in parts]
    return int(np.random.SeedSequence(words).generate_state(1, dtype=np.uint64)[0] >> 1)


def shuffle_buffer_order(items: Sequence[K], buffer_size: int, rng: np.random.Generator) -> list[K]:
    """The emission order of a shuffle buffer fed ``items`` in sequence.

    Each incoming item goes into the buffer; once the buffer holds ``buffer_size`` items, an incoming item first
    evicts (emits) a uniformly chosen buffered item and takes its place; at the end the rest leave in random order.
    An item is therefore never emitted before it has arrived, and at most ``buffer_size`` items wait at once.
    ``buffer_size <= 1`` returns the input order.
    """
    if buffer_size <= 1:
        return list(items)
    out: list[K] = []
    buf: list[K] = []
    for item in items:
        if len(buf) < buffer_size:
            buf.append(item)
            continue
        j = int(rng.integers(len(buf)))
        out.append(buf[j])
        buf[j] = item
    out.extend(buf[i] for i in rng.permutation(len(buf)))
    return out


def plan_epoch(
    scenes: Sequence[SceneLength],
    *,
    seed: int,
    epoch: int,
    batch_size: int,
    shuffle_buffer: int,
    rank: int = 0,
    world_size: int = 1,
    shuffle_scenes: bool = True,
) -> EpochPlan:
    """Plan one epoch for one rank.

    1. Scenes are permuted with a generator seeded by (seed, epoch) -- the same on every rank -- and dealt out
       round-robin: rank r streams scenes ``r, r + world, ...`` of the permutation.
    2. The rank's keyframes in streaming order pass through a simulated shuffle buffer
       (:func:`shuffle_buffer_order`, generator seeded by (seed, epoch, rank)).
    3. All ranks run ``min_r floor(n_samples_r / batch_size)`` steps (computed from the scene lengths, identical on
       every rank, as DDP requires); the samples beyond are dropped this epoch.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} not in [0, {world_size})")
    names = [s.scene_name for s in scenes]
    lengths = {s.scene_name: int(s.n_keyframes) for s in scenes}
    if shuffle_scenes:
        perm = np.random.default_rng(derive_seed(seed, epoch, "scenes")).permutation(len(names))
        names = [names[i] for i in perm]
    per_rank = [names[r::world_size] for r in range(world_size)]
    n_steps = min(sum(lengths[n] for n in rank_names) // batch_size for rank_names in per_rank)
    order = per_rank[rank]
    keys = [SampleKey(n, i) for n in order for i in range(lengths[n])]
    rng = np.random.default_rng(derive_seed(seed, epoch, rank, "shuffle"))
    emitted = shuffle_buffer_order(keys, shuffle_buffer, rng)
    return EpochPlan(epoch=epoch, scene_order=order, samples=emitted[: n_steps * batch_size], n_steps=n_steps,
                     batch_size=batch_size)


def temporal_windows(keyframes: Iterable[K], horizon: int) -> Iterator[tuple[int, list[K]]]:
    """Yield ``(t, frames)`` for every keyframe t of one scene, reading ``keyframes`` exactly once, in order.

    ``frames`` has ``2 * horizon + 1`` entries: the keyframes at offsets ``-H..+H`` of t, where an offset beyond
    the scene's ends is clamped to the first / last keyframe. The buffer never holds more than 2H+1 keyframes.

    Example (H=1, scene a b c): (0, [a, a, b]), (1, [a, b, c]), (2, [b, c, c]).
    """
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    buf: collections.deque = collections.deque()  # keyframes first..last currently held
    first = 0  # scene index of buf[0]
    n_read = 0
    t = 0
    it = iter(keyframes)
    exhausted = False

    def window(t_: int, last: int) -> list[K]:
        return [buf[min(max(t_ + o, 0), last) - first] for o in range(-horizon, horizon + 1)]

    while True:
        while not exhausted and n_read <= t + horizon:
            try:
                buf.append(next(it))
                n_read += 1
            except StopIteration:
                exhausted = True
        if t >= n_read:
            return
        # clamped at the start: index 0 stays in the buffer while t < H (drop only below t - H)
        while first < t - horizon:
            buf.popleft()
            first += 1
        yield t, window(t, n_read - 1)
        t += 1


def stream_samples(
    plan: EpochPlan,
    iter_scene_keyframes: Callable[[str], Iterable[K]],
    build: Callable[[SampleKey, list[K]], object],
    horizon: int,
    skip: int = 0,
    on_buffer_size: Optional[Callable[[int], None]] = None,
) -> Iterator[object]:
    """Realise ``plan``: yield ``build(key, window)`` for ``plan.samples[skip:]`` in plan order.

    ``iter_scene_keyframes(name)`` streams one scene's keyframes in time order (each read once);
    ``build(key, frames)`` turns a temporal window (see :func:`temporal_windows`) into a sample. Samples are built as
    soon as their window is complete and held until their turn: at most ``shuffle_buffer`` of them at once (the plan
    came out of a shuffle buffer of that size). Scenes holding none of the wanted samples are not read.
    ``on_buffer_size`` (tests, benchmarks) is called with the number of waiting samples after each build.
    """
    order = plan.samples[skip:]
    wanted = set(order)
    wanted_scenes = {k.scene_name for k in order}
    pending: dict[SampleKey, object] = {}
    pos = 0
    for name in plan.scene_order:
        if name not in wanted_scenes:
            continue
        for t, frames in temporal_windows(iter_scene_keyframes(name), horizon):
            key = SampleKey(name, t)
            if key in wanted:
                pending[key] = build(key, frames)
                if on_buffer_size is not None:
                    on_buffer_size(len(pending))
            while pos < len(order) and order[pos] in pending:
                yield pending.pop(order[pos])
                pos += 1
            if pos == len(order):
                return
    if pos != len(order):
        missing = order[pos]
        raise DataError(f"stream ended before planned sample {missing} (scene shorter than its manifest entry?)")
