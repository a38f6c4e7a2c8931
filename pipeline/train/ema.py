"""Exponential moving average of the model weights (``train.ema``, ``train.ema_decay``)."""
from __future__ import annotations

import torch

__all__ = ["EMA"]


class EMA:
    """Exponential moving average of a model's floating-point state: ``e <- d e + (1 - d) p`` after each step.

    The decay warms up as ``min(d, (1 + n) / (10 + n))`` over the first updates so early weights do not dominate.
    Integer buffers (e.g. batch-norm counters) are copied.
    """

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.state[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.state[k].copy_(v)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "state": self.state}

    def load_state_dict(self, sd: dict) -> None:
        self.decay, self.updates = sd["decay"], sd["updates"]
        for k, v in sd["state"].items():
            self.state[k].copy_(v)
