"""Learning-rate schedules (``train.lr_schedule``): ``cosine_steps`` and ``authors``.

``cosine_steps``: linear warmup, an optional constant hold, then cosine decay per optimiser step to ``min_lr``.
For step s (0-based) with warmup W, hold P and total S steps:

    lr(s) = lr * (s + 1) / W                                   for s < W
    lr(s) = lr                                                 for W <= s < W + P
    lr(s) = min_lr + (lr - min_lr) * (1 + cos(pi * p)) / 2,    p = (s - W - P) / max(1, S - W - P)  (clamped to 1)

``authors``: the authors' ``CustomCosineAnealing`` (mmcv's ``CosineAnnealingLrUpdaterHook`` by epoch, with a
linear warmup and a start epoch): a per-epoch "regular" rate, constant before epoch ``hold_epochs`` (their
``start_at = 7``) and cosine-annealed per epoch after it, scaled during the first W steps by the linear warmup
that starts at ``warmup_ratio`` (1e-3). For step s in epoch e (0-based) of E epochs, hold P epochs:

    r(e)  = lr                                                          for e < P
    r(e)  = min_lr + (lr - min_lr) * (1 + cos(pi * (e - P) / max(1, E - P))) / 2     for e >= P
    lr(s) = r(e) * (warmup_ratio + (1 - warmup_ratio) * s / W)          for s < W
    lr(s) = r(e)                                                        for s >= W

So lr(0) = warmup_ratio * lr, the rate is constant through epoch P (e = P gives r = lr) and drops at each epoch
start after it; the last epoch (e = E - 1) runs at ``r(E - 1) > min_lr`` (3.0e-6 for lr 1e-4, min_lr 1e-6, P 7,
E 18), ``min_lr`` itself would be epoch E's. Steps past the last planned epoch run at ``min_lr``.
"""
from __future__ import annotations

import bisect
import math
from typing import Callable, Optional, Sequence

import torch

from langocc.errors import ConfigError

__all__ = ["LR_SCHEDULES", "lr_at", "authors_lr_at", "epoch_starts", "make_scheduler", "scheduler_from_config"]

LR_SCHEDULES = ("cosine_steps", "authors")


def lr_at(step: int, *, lr: float, min_lr: float, warmup_steps: int, total_steps: int, hold_steps: int = 0) -> float:
    """The learning rate of optimiser step ``step`` under ``cosine_steps`` (see the module docstring)."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    if step < warmup_steps + hold_steps:
        return lr
    span = max(1, total_steps - warmup_steps - hold_steps)
    p = min(1.0, (step - warmup_steps - hold_steps) / span)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


def epoch_starts(epoch_steps: Sequence[int]) -> list[int]:
    """The first step of each epoch: ``[0, n_0, n_0 + n_1, ...]`` (one entry per epoch) for epochs of
    ``epoch_steps[e]`` steps."""
    out, total = [], 0
    for n in epoch_steps:
        out.append(total)
        total += int(n)
    return out


def authors_lr_at(step: int, *, lr: float, min_lr: float, warmup_steps: int, warmup_ratio: float,
                  hold_epochs: int, starts: Sequence[int], total_steps: Optional[int] = None) -> float:
    """The learning rate of optimiser step ``step`` under ``authors`` (see the module docstring); ``starts`` =
    :func:`epoch_starts` of the run's epochs (E = ``len(starts)``). ``total_steps`` (the steps of all E epochs): a
    step at or past it runs at ``min_lr``."""
    n_epochs = len(starts)
    if n_epochs == 0:
        raise ValueError("the authors' schedule needs at least one epoch")
    if total_steps is not None and step >= total_steps:
        regular = min_lr
    else:
        e = bisect.bisect_right(starts, step) - 1
        if e < hold_epochs:
            regular = lr
        else:
            p = min(1.0, (e - hold_epochs) / max(1, n_epochs - hold_epochs))
            regular = min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))
    if step < warmup_steps:
        return regular * (warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps)
    return regular


def make_scheduler(optimizer: torch.optim.Optimizer, *, lr: float, min_lr: float, warmup_steps: int,
                   total_steps: int, hold_steps: int = 0, schedule: str = "cosine_steps", warmup_ratio: float = 1e-3,
                   hold_epochs: int = 0, epoch_steps: Optional[Sequence[int]] = None,
                   ) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR whose factor is ``lr(step) / lr`` of ``schedule`` (the optimizer's base lr must be ``lr``).

    ``cosine_steps`` uses ``warmup_steps``, ``total_steps``, ``hold_steps``; ``authors`` uses ``warmup_steps``,
    ``warmup_ratio``, ``hold_epochs`` and ``epoch_steps`` (the steps of each of the run's epochs)."""
    if lr <= 0:
        raise ValueError(f"lr must be > 0, got {lr}")
    if schedule == "cosine_steps":
        def factor(step: int) -> float:
            return lr_at(step, lr=lr, min_lr=min_lr, warmup_steps=warmup_steps, total_steps=total_steps,
                         hold_steps=hold_steps) / lr
    elif schedule == "authors":
        if not epoch_steps:
            raise ValueError("the authors' schedule needs epoch_steps (the steps of each epoch)")
        starts = epoch_starts(epoch_steps)
        end = starts[-1] + int(epoch_steps[-1])

        def factor(step: int) -> float:
            return authors_lr_at(step, lr=lr, min_lr=min_lr, warmup_steps=warmup_steps, warmup_ratio=warmup_ratio,
                                 hold_epochs=hold_epochs, starts=starts, total_steps=end) / lr
    else:
        raise ValueError(f"unknown schedule {schedule!r} (known: {', '.join(LR_SCHEDULES)})")
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def scheduler_from_config(optimizer: torch.optim.Optimizer, tc, total_steps: int,
                          epoch_steps: Callable[[], Sequence[int]]) -> torch.optim.lr_scheduler.LambdaLR:
    """The scheduler of a :class:`~langocc.config.TrainConfig` ``tc`` (``train.lr_schedule`` and its keys);
    ``epoch_steps()`` gives the steps of each of the ``train.epochs`` epochs (called for ``authors`` only).
    ConfigError naming the key for a value out of range."""
    if tc.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"train.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {tc.lr_schedule!r}")
    if not 0.0 <= tc.warmup_ratio <= 1.0 or tc.hold_epochs < 0:
        raise ConfigError(f"train.warmup_ratio={tc.warmup_ratio} must be in [0, 1] and train.hold_epochs="
                          f"{tc.hold_epochs} >= 0")
    steps = list(epoch_steps()) if tc.lr_schedule == "authors" else None
    return make_scheduler(optimizer, lr=tc.lr, min_lr=tc.min_lr, warmup_steps=tc.warmup_steps,
                          total_steps=total_steps, hold_steps=tc.hold_steps, schedule=tc.lr_schedule,
                          warmup_ratio=tc.warmup_ratio, hold_epochs=tc.hold_epochs, epoch_steps=steps)
