"""The training loop shared by the diagnostic trainers (``image_distill.py``, ``point_distill.py``): a plain
optimiser loop over one loss, the held-out figure printed five times, and a LangOcc checkpoint at the end."""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable, Optional

import torch

from langocc.config import config_to_dict
from langocc.pipeline.train.checkpoint import CHECKPOINT_FORMAT, atomic_torch_save


def add_model_args(ap: argparse.ArgumentParser) -> None:
    """The arguments every diagnostic trainer takes: ``--cache``, ``--reducer``, ``--config`` and ``--set``."""
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--reducer", type=Path, default=None)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")


def train_and_save(net: torch.nn.Module, opt: torch.optim.Optimizer, steps: int, step_loss: Callable[[], torch.Tensor],
                   held_out: Callable[[], float], cfg, extra: dict, out: Path, *, sched=None,
                   grad_clip: Optional[float] = None) -> None:
    """``steps`` optimiser steps on ``step_loss()`` (one fresh batch per call); prints the train and ``held_out()``
    losses at every fifth of the run; writes ``{format, step, config, model, ema: None, **extra}`` to ``out``
    atomically (``langocc evaluate`` and ``train.init_from`` read it)."""
    t0 = time.time()
    for step in range(1, steps + 1):
        loss = step_loss()
        opt.zero_grad()
        loss.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
        opt.step()
        if sched is not None:
            sched.step()
        if step % max(1, steps // 5) == 0 or step == steps:
            print(f"step {step:5d}  train {loss.item():.3f}  held-out {held_out():.3f}  {time.time() - t0:.0f} s",
                  flush=True)
    state = {"format": CHECKPOINT_FORMAT, "step": steps, "config": config_to_dict(cfg), "model": net.state_dict(),
             "ema": None, **extra}
    atomic_torch_save(state, out)
    print(f"wrote {out}")
