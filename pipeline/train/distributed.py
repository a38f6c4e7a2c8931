"""Processes and devices of a training run: torchrun's environment, the device of each rank, agreement across ranks.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every process joins one process group (gloo on CPU, nccl on CUDA); a single
process runs without one. ``train.device``: ``auto`` (CUDA when available, else CPU) | ``cpu`` | ``cuda`` |
``cuda:N`` (``cuda`` is the process's ``LOCAL_RANK`` GPU).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from langocc.errors import ConfigError

__all__ = ["DistInfo", "init_distributed", "resolve_device", "device_kind", "all_ranks_agree"]


@dataclass
class DistInfo:
    """This process's place in the run: ``rank`` of ``world_size`` processes, GPU index ``local_rank``."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes the run's files."""
        return self.rank == 0


def device_kind(name: str) -> str:
    """``cuda`` or ``cpu``: the kind of device ``train.device`` = ``name`` resolves to."""
    return "cuda" if name.startswith("cuda") or (name == "auto" and torch.cuda.is_available()) else "cpu"


def init_distributed(kind: str) -> DistInfo:
    """Join torchrun's process group (backend nccl for ``kind`` cuda, gloo otherwise); one process: no group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if kind == "cuda" else "gloo")
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(),
                    local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device of ``train.device`` = ``name`` for the process with GPU index ``local_rank``."""
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"train.device={name} but CUDA is not available (use auto or cpu)")
    if name == "cuda":
        return torch.device(f"cuda:{local_rank}")
    return torch.device(name)


def all_ranks_agree(flag: bool, info: DistInfo) -> bool:
    """True when ``flag`` holds on every rank (a MIN all-reduce; ``flag`` itself for one process)."""
    ok = torch.tensor([1.0 if flag else 0.0])
    if info.enabled:
        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item() > 0)
