"""The optimisation loop: stream samples, render the predicted volumes at the rays, distil the teacher features.

One step (per rank):

1. the next ``batch_size`` samples of the epoch plan (:mod:`.stream`, :mod:`.batch`);
2. ``LangOccNet(images, K, T_ego_cam) -> density [B, X, Y, Z], features [B, L, X, Y, Z]`` (autocast bf16 on CUDA
   when ``train.amp``);
3. volume rendering of each sample's rays in fp32 (:func:`langocc.rendering.render_outputs`), loss by name
   (:mod:`langocc.losses`) with zero weight for rays that never hit the volume, averaged over the batch;
4. non-finite loss -> :class:`TrainingDiverged` (names the step and sample tokens; no checkpoint is written after
   it, so the last good one stays); else backward, gradient clipping, AdamW, LR schedule, EMA;
5. every ``log_every`` steps a JSONL line (and TensorBoard scalars where installed), every ``checkpoint_every``
   steps an atomic checkpoint; at the end ``RUN_DIR/checkpoint.pt`` and ``RUN_DIR/loss.png``.

Determinism: sample content is seeded by (seed, epoch, scene, keyframe), the order by (seed, epoch, rank), the
stratified jitter by a torch.Generator whose state is checkpointed, so ``--resume`` reproduces the losses of an
uninterrupted run on CPU. Multi-process: under ``torchrun`` (WORLD_SIZE > 1) the model is wrapped in DDP (gloo on
CPU, nccl on CUDA), every rank streams its own scenes and only rank 0 writes files.
"""
from __future__ import annotations

import copy
import functools
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Protocol, Sequence

import numpy as np
import torch
import torch.distributed as dist

from langocc.augmentation import check_bda_grid
from langocc.config import ExperimentConfig, config_from_dict, config_to_dict
from langocc.errors import ConfigError, DataError, LangOccError
from langocc.losses import (carving_bce, get_loss, image_distill_cosine, lidar_depth_l1, lidar_occupancy_points,
                            occupancy_bce, ray_weights_from_opacity)
from langocc.rendering import render_outputs

from .batch import (Batch, TrainSample, build_image_sample, build_sample, carving_options, collate, frames_kwargs,
                    ray_limits)
from .checkpoint import atomic_link, latest_checkpoint, load_checkpoint, save_checkpoint
from .prefetch import planned_samples
from .region_weights import RegionWeightCache
from .schedule import make_scheduler
from .stream import EpochPlan, SampleKey, SceneLength, derive_seed, plan_epoch

log = logging.getLogger(__name__)

RESUMABLE_CHANGES = ("train.max_steps", "train.max_minutes", "train.epochs", "train.checkpoint_every",
                     "train.log_every", "train.keep_checkpoints", "train.num_threads", "train.device",
                     "data.workers", "data.prefetch")
"""Config keys that may differ between a checkpoint and the ``--resume`` invocation (bookkeeping / stopping, and how
samples are built, which does not change them)."""


class TrainingDiverged(LangOccError):
    """The loss became NaN / inf; the message names the step, the samples and the last good checkpoint."""


class SceneSource(Protocol):
    """What the trainer reads: scene lengths for planning and one scene's keyframes in time order."""

    def lengths(self) -> list[SceneLength]: ...

    def iter_keyframes(self, scene_name: str) -> Iterable: ...


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Optional[Path]
    steps: int
    last_loss: float
    metrics_path: Path
    stopped_by: str  # "steps" | "epochs" | "time"
    history: list[dict] = field(default_factory=list)


@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return _Dist(rank=dist.get_rank(), world_size=dist.get_world_size(),
                 local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"train.device={name} but CUDA is not available (use auto or cpu)")
    if name == "cuda":
        return torch.device(f"cuda:{local_rank}")
    return torch.device(name)


def init_density_bias(model: torch.nn.Module, density: float) -> None:
    """Set the density head's output bias to ``logit(density)`` (ConfigError if the model has no such head).

    With the head's hidden layers at their random init the initial density is then close to ``density`` in every
    voxel (sigmoid(logit(p) + small)).
    """
    if not 0.0 < density < 1.0:
        raise ConfigError(f"train.density_init must be in (0, 1), got {density}")
    head = getattr(model, "density_head", None)
    last = None
    if head is not None:
        linears = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
        last = linears[-1] if linears else None
    if last is None or last.bias is None or last.out_features != 1:
        raise ConfigError("train.density_init: the model has no density_head ending in a Linear(., 1)")
    with torch.no_grad():
        last.bias.fill_(math.log(density / (1.0 - density)))


def frozen_modules(model: torch.nn.Module, names) -> list[torch.nn.Module]:
    """Freeze the submodules ``names`` of ``model`` (``train.freeze``): ``requires_grad = False`` on their
    parameters. Returns the modules (the caller keeps them in eval mode); an unknown name is a ConfigError."""
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) and n for n in names):
        raise ConfigError(f"train.freeze must be a list of submodule names, e.g. [encoder, image_head]; got {names!r}")
    mods = []
    for name in names:
        try:
            mod = model.get_submodule(name)
        except AttributeError:
            top = sorted(n for n, _ in model.named_children())
            raise ConfigError(f"train.freeze: the model has no submodule {name!r} (top level: {', '.join(top)})") from None
        for p in mod.parameters():
            p.requires_grad_(False)
        mods.append(mod)
    return mods


def load_init_weights(model: torch.nn.Module, path: Path, feature_space: Optional[dict] = None) -> None:
    """Start ``model`` from the model weights of the LangOcc checkpoint ``path`` (``train.init_from``). A missing or
    unreadable file, weights of another architecture or feature size, or a checkpoint whose language features live
    in another space (teacher, dimension, reducer) than ``feature_space`` is a one-line ConfigError naming the file."""
    try:
        state = load_checkpoint(path)
    except DataError as e:
        raise ConfigError(f"train.init_from: {e}") from None
    theirs = state.get("model_feature_space")
    if feature_space is not None and theirs is not None and theirs != feature_space:
        raise ConfigError(f"train.init_from: {path} predicts features in {theirs}, this run in {feature_space} "
                          f"(another teacher, dimension or reducer)")
    # model.image_head is a training aid: its weights may be absent on either side (a fresh head, or one dropped),
    # unless model.lifted_image_head makes it part of the voxel features
    lifted = bool(getattr(getattr(model, "cfg", None), "lifted_image_head", False))
    aid = lambda k: k.startswith("image_head.") and not lifted  # noqa: E731
    own = model.state_dict()
    weights = {k: v for k, v in state["model"].items() if not aid(k) or k in own}
    weights.update({k: v for k, v in own.items() if aid(k) and k not in weights})
    missing = sorted(set(own) - set(weights))
    extra = sorted(set(weights) - set(own))
    shape = sorted(k for k in set(own) & set(weights) if tuple(own[k].shape) != tuple(weights[k].shape))
    if missing or extra or shape:
        first = (f"missing {missing[0]}" if missing else f"unexpected {extra[0]}" if extra else
                 f"{shape[0]} has shape {tuple(weights[shape[0]].shape)}, the model {tuple(own[shape[0]].shape)}")
        raise ConfigError(f"train.init_from: {path} does not fit this model ({len(missing)} missing, {len(extra)} "
                          f"unexpected, {len(shape)} mismatched tensors; {first})")
    model.load_state_dict(weights)
    log.info("model weights from %s", path)


class EMA:
    """Exponential moving average of a model's floating-point state: ``e <- d e + (1 - d) p`` after each step.

    The decay warms up as ``min(d, (1 + n) / (10 + n))`` over the first updates so early weights do not dominate.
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


def _diff_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff_keys(va, vb, key + ".")
        elif va != vb:
            out.append(key)
    return out


def _batches(samples: Iterator[TrainSample], batch_size: int) -> Iterator[list[TrainSample]]:
    buf: list[TrainSample] = []
    for s in samples:
        buf.append(s)
        if len(buf) == batch_size:
            yield buf
            buf = []


def plot_loss_curves(history: Sequence[dict], path: Path) -> None:
    """PNG of the training loss (raw and smoothed) and the learning rate against the step (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = np.array([h["step"] for h in history])
    loss = np.array([h["loss"] for h in history])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, lw=0.8, alpha=0.5, label="loss")
    if len(loss) >= 5:
        k = max(2, len(loss) // 20)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, lw=1.8, label=f"loss (mean of {k})")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log" if loss.min() > 0 else "linear")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps, [h["lr"] for h in history], color="gray", lw=0.8, ls="--", label="lr")
    ax2.set_ylabel("learning rate")
    ax.legend(loc="upper right")
    ax.set_title("training loss")
    fig.tight_layout()
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


class Trainer:
    """Holds the model, optimiser and bookkeeping of one run (see the module docstring)."""

    def __init__(self, cfg: ExperimentConfig, source: SceneSource, run_dir: Path, *,
                 reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None, extra_state: Optional[dict] = None,
                 resume: bool = False, progress: bool = False,
                 model_factory: Optional[Callable[[ExperimentConfig], torch.nn.Module]] = None):
        self.cfg = cfg
        self.source = source
        self.run_dir = Path(run_dir)
        self.reduce = reduce
        self.extra_state = dict(extra_state or {})
        self.progress = progress
        tc = cfg.train
        if tc.num_threads:
            torch.set_num_threads(tc.num_threads)
        kind = "cuda" if tc.device.startswith("cuda") or (tc.device == "auto" and torch.cuda.is_available()) else "cpu"
        self.dist = _init_distributed(kind)
        self.device = resolve_device(tc.device, self.dist.local_rank)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self.amp = bool(tc.amp and self.device.type == "cuda")
        self.loss_fn = get_loss(cfg.loss.name)
        if cfg.loss.name != "rgb_mse":
            self.loss_fn = functools.partial(self.loss_fn, normalize_pred=cfg.loss.normalize_pred)
        self.target = "rgb" if cfg.loss.name == "rgb_mse" else "features"
        if cfg.data.ray_source not in ("lidar", "grid"):
            raise ConfigError(f"data.ray_source must be lidar or grid, got {cfg.data.ray_source!r}")
        for key in ("depth_weight", "lidar_occupancy_weight"):
            w = getattr(cfg.loss, key)
            if w < 0 or (w > 0 and cfg.data.ray_source != "lidar"):
                raise ConfigError(f"loss.{key}={w} needs a value >= 0 and, when > 0, data.ray_source=lidar "
                                  f"(grid rays have no LiDAR distance)")
        if cfg.loss.lidar_carving_weight < 0 or cfg.loss.carving_rays < 1:
            raise ConfigError(f"loss.lidar_carving_weight={cfg.loss.lidar_carving_weight} must be >= 0 and "
                              f"loss.carving_rays={cfg.loss.carving_rays} >= 1")
        if cfg.loss.image_distill_weight < 0 or (cfg.loss.image_distill_weight > 0) != cfg.model.image_head:
            raise ConfigError(f"loss.image_distill_weight={cfg.loss.image_distill_weight} must be >= 0, and > 0 exactly "
                              f"when model.image_head=true (the head is trained by that loss alone)")
        if not 0.0 <= cfg.loss.image_distill_balance <= 1.0 or (cfg.loss.image_distill_balance > 0
                                                               and cfg.loss.image_distill_weight <= 0):
            raise ConfigError(f"loss.image_distill_balance={cfg.loss.image_distill_balance} must be a cosine "
                              f"threshold in [0, 1] (0 = off), and needs loss.image_distill_weight > 0 (it weighs "
                              f"that loss's cells)")
        if tc.image_only:
            if not cfg.model.image_head:
                raise ConfigError("train.image_only trains the 2D path alone: it needs model.image_head=true and "
                                  "loss.image_distill_weight > 0")
            lidar = [k for k in ("depth_weight", "lidar_occupancy_weight", "lidar_carving_weight")
                     if getattr(cfg.loss, k) > 0]
            if lidar:
                raise ConfigError(f"train.image_only trains no 3D part: loss.{lidar[0]} must be 0")
        if cfg.data.num_input_frames < 1:
            raise ConfigError(f"data.num_input_frames must be >= 1 (1 = the current keyframe only), got "
                              f"{cfg.data.num_input_frames}")
        self.horizon = 0 if tc.image_only else max(cfg.data.horizon, cfg.data.num_input_frames - 1)
        """Frames either side of a sample's keyframe that its window streams (none for the 2D path alone): the
        rendering horizon, or the previous keyframes the encoder sees if they reach further back."""
        a = cfg.data.augment
        if a.ida_resize[0] > a.ida_resize[1] or a.ida_resize[0] <= -1.0 or a.ida_rotate_deg < 0:
            raise ConfigError(f"data.augment: ida_resize={list(a.ida_resize)} must be [lo, hi] with -1 < lo <= hi "
                              f"and ida_rotate_deg={a.ida_rotate_deg} >= 0")
        if a.bda_flip:
            check_bda_grid(cfg.grid.bounds)
        if cfg.data.workers < 0 or cfg.data.prefetch < 1:
            raise ConfigError(f"data.workers={cfg.data.workers} must be >= 0 and data.prefetch={cfg.data.prefetch} >= 1")
        kappa = cfg.loss.image_distill_balance
        self.region_weights = RegionWeightCache(kappa) if kappa > 0 and not a.ida else None
        """The region-balanced loss's weights per keyframe (its maps are the same at every visit without IDA)."""
        self.scenes = source.lengths()
        if not self.scenes:
            raise ConfigError(f"no scenes of split {cfg.data.split!r} to train on")

        torch.manual_seed(derive_seed(tc.seed, "init"))  # identical initial weights on every rank
        if model_factory is None:
            from langocc.model import LangOccNet

            model_factory = LangOccNet
        self.model = model_factory(cfg).to(self.device)
        if tc.density_init is not None:
            init_density_bias(self.model, tc.density_init)
        if tc.init_from and not resume:
            load_init_weights(self.model, Path(tc.init_from), self.extra_state.get("model_feature_space"))
        self.frozen = frozen_modules(self.model, tc.freeze)
        # the 2D head's maps come from the encoder's context maps and image_head: with both frozen the distillation
        # term has no gradient (and builds no graph), so it is only logged, not added to the loss
        two_d = [getattr(self.model, name, None) for name in ("encoder", "image_head")]
        self.distill_trains = any(p.requires_grad for m in two_d if m is not None for p in m.parameters())
        self.ema = EMA(self.model, tc.ema_decay) if tc.ema else None
        trained = [p for p in self.model.parameters() if p.requires_grad]
        if not trained:
            raise ConfigError(f"train.freeze={list(tc.freeze)} leaves no parameter to train")
        self.optimizer = torch.optim.AdamW(trained, lr=tc.lr, weight_decay=tc.weight_decay)
        self.total_steps = self._total_steps()
        self.scheduler = make_scheduler(self.optimizer, lr=tc.lr, min_lr=tc.min_lr, warmup_steps=tc.warmup_steps,
                                        total_steps=self.total_steps, hold_steps=tc.hold_steps)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(derive_seed(tc.seed, self.dist.rank, "render"))
        torch.manual_seed(derive_seed(tc.seed, self.dist.rank, "global"))
        self.step = 0
        self.epoch = 0
        self.step_in_epoch = 0
        self.history: list[dict] = []
        self.last_good: Optional[Path] = None
        if resume:
            self._resume()
        self.net = self.model
        if self.dist.enabled:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=tc.image_only)  # the 2D path alone leaves the 3D part without gradients
        self.metrics_path = self.run_dir / "metrics.jsonl"
        self.tb = None

    # ---- planning -------------------------------------------------------------------------------------------
    def _plan(self, epoch: int) -> EpochPlan:
        tc, dc = self.cfg.train, self.cfg.data
        return plan_epoch(self.scenes, seed=tc.seed, epoch=epoch, batch_size=tc.batch_size,
                          shuffle_buffer=dc.shuffle_buffer, rank=self.dist.rank, world_size=self.dist.world_size,
                          shuffle_scenes=dc.shuffle_scenes)

    def _total_steps(self) -> int:
        tc = self.cfg.train
        if tc.max_steps is not None:
            return int(tc.max_steps)
        total = sum(self._plan(e).n_steps for e in range(tc.epochs))
        if total == 0:
            raise ConfigError(f"no training steps: {sum(s.n_keyframes for s in self.scenes)} keyframes on "
                              f"{self.dist.world_size} rank(s) is less than train.batch_size={tc.batch_size}")
        return total

    def _build(self, epoch: int) -> Callable[[SampleKey, list], TrainSample]:
        dc, tc = self.cfg.data, self.cfg.train

        carving = carving_options(self.cfg) if self.cfg.loss.lidar_carving_weight > 0 else None
        if tc.image_only:
            def build_2d(key: SampleKey, frames: list) -> TrainSample:
                return build_image_sample(key, frames[0], image_size=tuple(self.cfg.model.image_size),
                                          reduce=self.reduce, augment=dc.augment, augment_rng=np.random.default_rng(
                                              derive_seed(tc.seed, epoch, key.scene_name, key.index, "augment")))

            return build_2d

        window = self.horizon

        def build(key: SampleKey, frames: list) -> TrainSample:
            rng = np.random.default_rng(derive_seed(tc.seed, epoch, key.scene_name, key.index, "rays"))
            previous = [frames[window - k] for k in range(1, dc.num_input_frames)]  # t-1, ... (clamped)
            frames = frames[window - dc.horizon:window + dc.horizon + 1]
            return build_sample(key, frames, horizon=dc.horizon, previous=previous, n_rays=dc.rays_per_sample,
                                source=dc.ray_source, image_size=tuple(self.cfg.model.image_size), rng=rng, reduce=self.reduce,
                                target=self.target, carving=carving, **ray_limits(self.cfg),
                                with_teacher_maps=self.cfg.loss.image_distill_weight > 0, augment=dc.augment,
                                augment_rng=np.random.default_rng(
                                    derive_seed(tc.seed, epoch, key.scene_name, key.index, "augment")))

        return build

    # ---- checkpoints ----------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        rng = {"torch": torch.get_rng_state(), "render": self.generator.get_state()}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "step": self.step, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
            "model": self.model.state_dict(), "ema": self.ema.state if self.ema else None,
            "ema_meta": self.ema.state_dict() if self.ema else None,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(), "rng": rng,
            "config": config_to_dict(self.cfg), "history": self.history, "world_size": self.dist.world_size,
            **self.extra_state,
        }

    def _resume(self) -> None:
        path = latest_checkpoint(self.run_dir)
        if path is None:
            log.info("--resume: no checkpoint in %s, starting from scratch", self.run_dir)
            return
        state = load_checkpoint(path, map_location=self.device)
        # through the dataclasses, so a field added since the checkpoint was written counts as its default
        saved = config_to_dict(config_from_dict(state["config"]))
        diff = [k for k in _diff_keys(saved, config_to_dict(self.cfg)) if k not in RESUMABLE_CHANGES]
        if diff:
            raise ConfigError(f"{path}: --resume with a different config ({', '.join(diff[:6])}); "
                              f"use the run's config.yaml or a new --out")
        if state.get("world_size", 1) != self.dist.world_size:
            raise ConfigError(f"{path}: written by {state.get('world_size')} process(es), resuming with "
                              f"{self.dist.world_size}; the data order would change")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.ema is not None and state.get("ema_meta") is not None:
            self.ema.load_state_dict(state["ema_meta"])
        torch.set_rng_state(state["rng"]["torch"].cpu())
        self.generator.set_state(state["rng"]["render"].cpu() if self.device.type == "cpu" else state["rng"]["render"])
        if "cuda" in state["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        self.step, self.epoch, self.step_in_epoch = state["step"], state["epoch"], state["step_in_epoch"]
        self.history = list(state.get("history", []))
        self.last_good = path
        log.info("resumed from %s at step %d (epoch %d, step %d of it)", path, self.step, self.epoch,
                 self.step_in_epoch)

    def save(self) -> Optional[Path]:
        if not self.dist.is_main:
            return None
        path = save_checkpoint(self.state_dict(), self.run_dir, keep=self.cfg.train.keep_checkpoints)
        self.last_good = self.run_dir / "checkpoints" / "last.pt"
        plot_loss_curves(self.history, self.run_dir / "loss.png")
        return path

    # ---- one step -------------------------------------------------------------------------------------------
    def loss_of(self, batch: Batch, training: bool = True) -> tuple[torch.Tensor, dict]:
        """Forward + render + loss for one batch; returns the scalar loss and per-batch statistics."""
        if self.cfg.train.image_only:
            return self._image_loss(batch)
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            out = self.net(batch.images, batch.K, batch.T_ego_cam, **frames_kwargs(self.cfg.data.num_input_frames))
        density = out.density.float()
        # render.fast: from the factored feature volume (the dense [L, X, Y, Z] one is never formed); else the dense
        # reference (the head at every voxel, render_rays_reference)
        results = render_outputs(out, list(batch.origins), list(batch.directions), self.cfg.grid, self.cfg.render,
                                 training=training, generator=self.generator)
        losses, opacity = [], []
        for b, rr in enumerate(results):
            w = ray_weights_from_opacity(rr.opacity)
            pred = rr.features
            if self.cfg.model.rgb_head:  # geometry baseline: rendered SH coefficients -> colour along the ray
                pred = self.model.features_to_rgb(pred, batch.directions[b])
            losses.append(self.loss_fn(pred, batch.targets[b], w) * self.cfg.loss.weight)
            opacity.append(rr.opacity.detach().mean())
        loss = torch.stack(losses).mean()
        depth_loss = None
        if self.cfg.loss.depth_weight > 0 and batch.ray_distance is not None:
            depth_loss = torch.stack([lidar_depth_l1(rr.depth, rr.opacity, batch.ray_distance[b], self.cfg.render.far)
                                      for b, rr in enumerate(results)]).mean()
            loss = loss + self.cfg.loss.depth_weight * depth_loss
        occ_loss = None
        if self.cfg.loss.lidar_occupancy_weight > 0 and batch.ray_distance is not None:
            occ_loss = torch.stack([self._lidar_occupancy_loss(density[b:b + 1], batch, b)
                                    for b in range(len(results))]).mean()
            loss = loss + self.cfg.loss.lidar_occupancy_weight * occ_loss
        carve_loss = None
        if self.cfg.loss.lidar_carving_weight > 0 and batch.occupancy_target is not None:
            carve_loss = carving_bce(density, batch.occupancy_target)
            loss = loss + self.cfg.loss.lidar_carving_weight * carve_loss
        distill_loss = None
        if self.cfg.loss.image_distill_weight > 0 and batch.teacher_maps is not None:
            distill_loss = image_distill_cosine(out.image_features.float().flatten(0, 1),
                                                batch.teacher_maps.flatten(0, 1), self.cfg.loss.image_distill_balance,
                                                self._region_weights(batch))
            if self.distill_trains:  # a frozen 2D path (train.freeze): logged only
                loss = loss + self.cfg.loss.image_distill_weight * distill_loss
        # the fast renderer drops samples with non-finite transmittance, so a NaN volume can give a finite loss:
        # check the network outputs too
        finite = bool(torch.isfinite(loss.detach())) and out.is_finite()
        stats = {"opacity": float(torch.stack(opacity).mean()), "density_mean": float(density.detach().mean()),
                 "finite": finite}
        if depth_loss is not None:
            stats["depth_loss"] = float(depth_loss.detach())
        if occ_loss is not None:
            stats["occupancy_loss"] = float(occ_loss.detach())
        if carve_loss is not None:
            stats["carving_loss"] = float(carve_loss.detach())
        if distill_loss is not None:
            stats["image_distill_loss"] = float(distill_loss.detach())
        return loss, stats

    def _image_loss(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        """``train.image_only``: the 2D head's distillation loss on the keyframe's teacher maps, nothing rendered."""
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            pred = self.net(batch.images, batch.K, batch.T_ego_cam, image_only=True)
        distill = image_distill_cosine(pred.float().flatten(0, 1), batch.teacher_maps.flatten(0, 1),
                                       self.cfg.loss.image_distill_balance, self._region_weights(batch))
        loss = self.cfg.loss.image_distill_weight * distill
        finite = bool(torch.isfinite(loss.detach())) and bool(torch.isfinite(pred.detach()).all())
        return loss, {"image_distill_loss": float(distill.detach()), "finite": finite}

    def _region_weights(self, batch: Batch) -> Optional[torch.Tensor]:
        """The batch's region-balanced loss weights from :attr:`region_weights`; None (the loss computes them) when
        the loss is not balanced or IDA is on."""
        if self.region_weights is None:
            return None
        return self.region_weights(batch.sample_tokens, batch.teacher_maps)

    def _lidar_occupancy_loss(self, density: torch.Tensor, batch: Batch, b: int) -> torch.Tensor:
        """``loss.lidar_occupancy_weight``'s term for sample ``b``: occupied half the finest voxel size behind each
        LiDAR return, 4 free points per beam up to the coarsest voxel size in front of it."""
        from langocc.model.langocc_net import query_density
        from langocc.rendering.sampling import inside_grid

        grid = self.cfg.grid
        vs = grid.voxel_size
        occupied, free = lidar_occupancy_points(batch.origins[b], batch.directions[b], batch.ray_distance[b],
                                                near=self.cfg.render.near, n_free=4, behind=0.5 * min(vs),
                                                margin=max(vs), generator=self.generator)
        occupied = occupied[inside_grid(occupied, grid)]  # outside the volume the density is 0 by definition
        free = free[inside_grid(free, grid)]
        return occupancy_bce(query_density(density, occupied[None], grid)[0],
                             query_density(density, free[None], grid)[0])

    def _all_finite(self, finite: bool) -> bool:
        ok = torch.tensor([1.0 if finite else 0.0])
        if self.dist.enabled:
            dist.all_reduce(ok, op=dist.ReduceOp.MIN)
        return bool(ok.item() > 0)

    def _stop_for_time(self, t_start: float) -> bool:
        mm = self.cfg.train.max_minutes
        flag = torch.tensor([1.0 if (mm is not None and (time.time() - t_start) / 60.0 >= mm) else 0.0])
        if self.dist.enabled:
            dist.broadcast(flag, src=0)
        return bool(flag.item() > 0)

    def _log(self, record: dict) -> None:
        self.history.append(record)
        if not self.dist.is_main:
            return
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step":
                    self.tb.add_scalar(f"train/{k}", v, record["step"])

    def _open_tensorboard(self) -> None:
        if not self.dist.is_main:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard is optional
            return
        self.tb = SummaryWriter(log_dir=str(self.run_dir / "tensorboard"))

    # ---- the loop -------------------------------------------------------------------------------------------
    def fit(self) -> TrainResult:
        tc = self.cfg.train
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._open_tensorboard()
        if self.step == 0 and self.dist.is_main and self.metrics_path.exists():
            self.metrics_path.unlink()  # a fresh run (not --resume) starts a fresh log
        if self.step > 0 and self.dist.is_main:  # drop log lines written after the checkpoint we resumed from
            self._rewrite_metrics()
        bar = None
        if self.progress and self.dist.is_main:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True)
        t_start = time.time()
        stopped_by = "steps" if tc.max_steps is not None else "epochs"
        last_loss = float("nan")
        self.model.train()
        for m in self.frozen:  # frozen modules keep their batch-norm statistics
            m.eval()
        done = self.step >= self.total_steps
        while not done:
            if tc.max_steps is None and self.epoch >= tc.epochs:
                break
            plan = self._plan(self.epoch)
            if plan.n_steps == 0:
                raise ConfigError(f"epoch {self.epoch} has no full batch (batch_size={tc.batch_size})")
            with planned_samples(plan, self.source.iter_keyframes, self._build(self.epoch), self.horizon,
                                 skip=self.step_in_epoch * tc.batch_size, workers=self.cfg.data.workers,
                                 prefetch=self.cfg.data.prefetch) as samples:
                t_step = time.time()
                for group in _batches(samples, tc.batch_size):
                    batch = collate(group).to(self.device)
                    last_loss, grad_norm, stats = self._optimizer_step(batch)
                    self.step += 1
                    self.step_in_epoch += 1
                    dt = time.time() - t_step
                    t_step = time.time()
                    # throughput: rays per second, camera images per second for the 2D path alone
                    n = batch.images.shape[0] * batch.images.shape[1] if tc.image_only else batch.n_rays
                    rate = n * self.dist.world_size / max(dt, 1e-9)
                    if self.step % tc.log_every == 0 or self.step == 1 or self.step == self.total_steps:
                        self._log({"step": self.step, "epoch": self.epoch, "loss": last_loss,
                                   "lr": self.optimizer.param_groups[0]["lr"], "grad_norm": grad_norm,
                                   "images_per_s" if tc.image_only else "rays_per_s": rate, "step_s": dt,
                                   "time_s": time.time() - t_start, **stats})
                    if bar is not None:
                        bar.update(1)
                        key, fmt = ("img_s", ".1f") if tc.image_only else ("rays_s", ",.0f")
                        bar.set_postfix({"loss": f"{last_loss:.4f}", key: f"{rate:{fmt}}"})
                    if self.step % tc.checkpoint_every == 0:
                        self.save()
                        t_step = time.time()  # checkpoint I/O is not part of the next step's rays/s
                    if self.step >= self.total_steps:
                        done = True
                        break
                    if self._stop_for_time(t_start):
                        stopped_by, done = "time", True
                        break
            if not done:
                self.epoch += 1
                self.step_in_epoch = 0
        if bar is not None:
            bar.close()
        final = None
        if self.dist.is_main:
            self.save()
            final = self.run_dir / "checkpoint.pt"
            atomic_link(self.run_dir / "checkpoints" / "last.pt", final)
        if self.tb is not None:
            self.tb.close()
        if self.dist.enabled:
            dist.barrier()
        return TrainResult(self.run_dir, final, self.step, last_loss, self.metrics_path, stopped_by,
                           list(self.history))

    def _optimizer_step(self, batch: Batch) -> tuple[float, float, dict]:
        """One step on ``batch``: loss, finite check (``TrainingDiverged`` naming the step and samples), backward,
        clipping, optimizer, scheduler, EMA. Returns (loss, gradient norm, the loss's stats)."""
        loss, stats = self.loss_of(batch)
        if not self._all_finite(stats.pop("finite")):
            where = f"{self.last_good}" if self.last_good else "none written yet"
            raise TrainingDiverged(
                f"non-finite loss or network output (loss {float(loss.detach())}) at step {self.step + 1} (epoch {self.epoch}), "
                f"samples {', '.join(batch.sample_tokens)}; last good checkpoint: {where}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.model)
        return float(loss.detach()), float(grad_norm), stats

    def _rewrite_metrics(self) -> None:
        lines = [json.dumps(h) for h in self.history]
        tmp = self.metrics_path.with_name(f"metrics.jsonl.tmp-{os.getpid()}")
        tmp.write_text("".join(line + "\n" for line in lines))
        os.replace(tmp, self.metrics_path)
