"""Processes and devices of a training run: torchrun's environment, the device of each rank, agreement across ranks.

Under ``torchrun`` (``WORLD_SIZE`` > 1) every process joins one process group (gloo on CPU, nccl on CUDA); a single
process runs without one. ``train.device``: ``auto`` (CUDA when available, else CPU) | ``cpu`` | ``cuda`` |
``cuda:N`` (``cuda`` is the process's ``LOCAL_RANK`` GPU). The logged metrics are means over the ranks
(:func:`mean_over_ranks`); ``train.sync_bn`` takes batch-norm statistics over all ranks (:func:`sync_batch_norm`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from langocc.errors import ConfigError

__all__ = ["DistInfo", "init_distributed", "resolve_device", "device_kind", "all_ranks_agree", "mean_over_ranks",
           "check_scenes_for_ranks", "sync_batch_norm"]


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


def mean_over_ranks(values: dict[str, float], info: DistInfo) -> dict[str, float]:
    """``values`` averaged over the ranks, ``sum_r v_r / world_size`` for each key (one float64 SUM all-reduce);
    ``values`` itself for one process. Every rank calls it at the same step with the same keys."""
    if not info.enabled or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return dict(zip(keys, (t / info.world_size).tolist()))


def check_scenes_for_ranks(n_scenes: int, info: DistInfo, split: str) -> None:
    """ConfigError when there are fewer training scenes than processes: each rank streams whole scenes
    (round-robin, :func:`.stream.plan_epoch`), so a rank without one would have no sample to train on."""
    if n_scenes < info.world_size:
        raise ConfigError(f"{n_scenes} training scene(s) of split {split!r} for {info.world_size} processes: every "
                          f"process streams whole scenes, so start at most {n_scenes} (torchrun --nproc_per_node)")


def sync_batch_norm(model: torch.nn.Module, info: DistInfo, device: torch.device, enabled: bool) -> torch.nn.Module:
    """``model`` with every BatchNorm converted to ``torch.nn.SyncBatchNorm`` (statistics over all ranks) when
    ``enabled`` (``train.sync_bn``) and the run has several processes; ``model`` unchanged otherwise. The
    parameters and buffers stay the same tensors. SyncBatchNorm runs on GPUs only: on CPU a ConfigError."""
    if not (enabled and info.enabled):
        return model
    if device.type != "cuda":
        raise ConfigError("train.sync_bn: SyncBatchNorm runs on CUDA devices only; set train.sync_bn=false for "
                          "CPU processes")
    return torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
