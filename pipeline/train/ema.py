"""Exponential moving average of the model weights (``train.ema``, ``train.ema_decay``, ``train.ema_ramp``)."""
from __future__ import annotations

import math

import torch

__all__ = ["EMA", "EMA_RAMPS", "AUTHORS_EMA_INIT_UPDATES", "AUTHORS_EMA_TIME_CONSTANT", "ema_decay_at"]

EMA_RAMPS = ("warmup", "authors")
AUTHORS_EMA_INIT_UPDATES = 10560
"""The authors' ``MEGVIIEMAHook(init_updates=10560)``: the update counter starts there, not at 0."""
AUTHORS_EMA_TIME_CONSTANT = 2000.0
"""The authors' (BEVDepth's) ramp ``d (1 - exp(-x / 2000))``."""


def ema_decay_at(n: int, decay: float, ramp: str = "warmup") -> float:
    """The decay of the n-th update (n = 1 for the first):

    * ``warmup``: ``min(d, (1 + n) / (10 + n))``;
    * ``authors``: ``d (1 - exp(-(10560 + n) / 2000))`` (BEVDepth's ``ModelEMA`` with the counter started at
      10560, as their hook does): 0.99391 at n = 0, 0.99592 at n = 1000, 0.99897 at n = 10000 for d = 0.999.
    """
    if ramp == "warmup":
        return min(decay, (1 + n) / (10 + n))
    if ramp == "authors":
        return decay * (1.0 - math.exp(-(AUTHORS_EMA_INIT_UPDATES + n) / AUTHORS_EMA_TIME_CONSTANT))
    raise ValueError(f"unknown EMA ramp {ramp!r} (known: {', '.join(EMA_RAMPS)})")


class EMA:
    """Exponential moving average of a model's floating-point state: ``e <- d_n e + (1 - d_n) p`` after the n-th
    step, ``d_n`` = :func:`ema_decay_at` of ``ramp`` (so early weights do not dominate).
    Integer buffers (e.g. batch-norm counters) are copied.
    """

    def __init__(self, model: torch.nn.Module, decay: float, ramp: str = "warmup"):
        if ramp not in EMA_RAMPS:
            raise ValueError(f"unknown EMA ramp {ramp!r} (known: {', '.join(EMA_RAMPS)})")
        self.decay = decay
        self.ramp = ramp
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = ema_decay_at(self.updates, self.decay, self.ramp)
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.state[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.state[k].copy_(v)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "ramp": self.ramp, "updates": self.updates, "state": self.state}

    def load_state_dict(self, sd: dict) -> None:
        self.decay, self.updates = sd["decay"], sd["updates"]
        self.ramp = sd.get("ramp", "warmup")
        for k, v in sd["state"].items():
            self.state[k].copy_(v)
