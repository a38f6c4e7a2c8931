"""Learning-rate schedule: linear warmup, an optional constant hold, then cosine decay to ``min_lr``.

For optimiser step s (0-based) with warmup W, hold P and total S steps:

    lr(s) = lr * (s + 1) / W                                   for s < W
    lr(s) = lr                                                 for W <= s < W + P
    lr(s) = min_lr + (lr - min_lr) * (1 + cos(pi * p)) / 2,    p = (s - W - P) / max(1, S - W - P)  (clamped to 1)

The authors' schedule warms up for 200 steps, holds until epoch 7 of 18, then decays to 1e-6.
"""
from __future__ import annotations

import math

import torch


def lr_at(step: int, *, lr: float, min_lr: float, warmup_steps: int, total_steps: int, hold_steps: int = 0) -> float:
    """The learning rate of optimiser step ``step`` (see the module docstring)."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    if step < warmup_steps + hold_steps:
        return lr
    span = max(1, total_steps - warmup_steps - hold_steps)
    p = min(1.0, (step - warmup_steps - hold_steps) / span)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * p))


def make_scheduler(optimizer: torch.optim.Optimizer, *, lr: float, min_lr: float, warmup_steps: int,
                   total_steps: int, hold_steps: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR whose factor is ``lr_at(step) / lr`` (the optimizer's base lr must be ``lr``)."""
    if lr <= 0:
        raise ValueError(f"lr must be > 0, got {lr}")

    def factor(step: int) -> float:
        return lr_at(step, lr=lr, min_lr=min_lr, warmup_steps=warmup_steps, total_steps=total_steps,
                     hold_steps=hold_steps) / lr

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
