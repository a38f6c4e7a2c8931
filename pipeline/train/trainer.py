"""The optimisation loop: stream samples, render the predicted volumes at the rays, distil the teacher features.

One step (per rank):

1. the next ``batch_size`` samples of the epoch plan (:mod:`.stream`, :mod:`.batch`, built in worker processes
   with ``data.workers``, :mod:`.prefetch`);
2. ``LangOccNet(images, K, T_ego_cam) -> density [B, X, Y, Z], features [B, L, X, Y, Z]`` (autocast bf16 on CUDA
   when ``train.amp``);
3. volume rendering of each sample's rays in fp32 (:func:`langocc.rendering.render_outputs`) and the objective
   (:mod:`.objective`: the rendering distillation, plus the LiDAR carving term when ``loss.lidar_carving_weight``
   > 0);
4. non-finite loss -> :class:`TrainingDiverged` (names the step and sample tokens; no checkpoint is written after
   it, so the last good one stays); else backward, gradient clipping, AdamW, LR schedule (:mod:`.schedule`), EMA
   (:mod:`.ema`);
5. every ``log_every`` steps a metrics record (:mod:`.metrics_log`), every ``checkpoint_every`` steps an atomic
   checkpoint (:mod:`langocc.pipeline.formats.checkpoint`); at the end ``RUN_DIR/checkpoint.pt`` and
   ``RUN_DIR/loss.png``.

The run stops after ``train.max_steps`` steps, or after ``train.epochs`` epochs when that is not set.

Determinism: sample content is seeded by (seed, epoch, scene, keyframe), the order by (seed, epoch, rank), the
stratified jitter by a torch.Generator whose state is checkpointed, so ``--resume`` reproduces the losses of an
uninterrupted run on CPU. Multi-process: under ``torchrun`` (WORLD_SIZE > 1) the model is wrapped in DDP (gloo on
CPU, nccl on CUDA, :mod:`.distributed`), every rank streams its own scenes and only rank 0 writes files.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Protocol

import numpy as np
import torch
import torch.distributed as dist

from langocc.config import ExperimentConfig, config_to_dict
from langocc.errors import ConfigError, LangOccError
from langocc.pipeline.formats.checkpoint import atomic_link, latest_checkpoint, load_checkpoint, save_checkpoint
from langocc.pipeline.formats.model_input import frames_kwargs
from langocc.rendering import render_outputs
from langocc.rgb_baseline import ray_colours

from .batch import Batch, TrainSample, build_sample, carving_options, collate, depth_options, ray_limits
from .checks import check_train_config, input_window
from .distributed import (all_ranks_agree, check_scenes_for_ranks, device_kind, init_distributed, mean_over_ranks,
                          resolve_device, sync_batch_norm)
from .ema import EMA
from .initial_weights import init_density_bias, load_init_weights
from .metrics_log import MetricsLog, RenderPreview, plot_loss_curves
from .objective import feature_loss, lidar_carving, lidar_depth, render_target, rendering_distillation
from .prefetch import planned_samples
from .resume import check_resumable
from .schedule import scheduler_from_config
from .stream import EpochPlan, SampleKey, SceneLength, derive_seed, plan_epoch

log = logging.getLogger(__name__)

__all__ = ["Trainer", "TrainResult", "TrainingDiverged", "SceneSource"]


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
    stopped_by: str  # "steps" | "epochs"
    history: list[dict] = field(default_factory=list)


def _batches(samples: Iterator[TrainSample], batch_size: int) -> Iterator[list[TrainSample]]:
    buf: list[TrainSample] = []
    for s in samples:
        buf.append(s)
        if len(buf) == batch_size:
            yield buf
            buf = []


class Trainer:
    """Holds the model, optimiser and bookkeeping of one run (see the module docstring)."""

    def __init__(self, cfg: ExperimentConfig, source: SceneSource, run_dir: Path, *,
                 reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None, extra_state: Optional[dict] = None,
                 resume: bool = False, progress: bool = False,
                 model_factory: Optional[Callable[[ExperimentConfig], torch.nn.Module]] = None):
        check_train_config(cfg)
        self.cfg = cfg
        self.source = source
        self.run_dir = Path(run_dir)
        self.reduce = reduce
        self.extra_state = dict(extra_state or {})
        self.progress = progress
        tc = cfg.train
        if tc.num_threads:
            torch.set_num_threads(tc.num_threads)
        self.dist = init_distributed(device_kind(tc.device))
        self.device = resolve_device(tc.device, self.dist.local_rank)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        else:
            # CPU runs are bit-identical for a seed and thread count: without this, some multi-threaded torch
            # kernels accumulate in a scheduling-dependent order (at 2 threads two runs of the cpu preset differ
            # in the 4th digit of the loss after 5 steps; with it they match, at no measurable cost)
            torch.use_deterministic_algorithms(True, warn_only=True)
        self.amp = bool(tc.amp and self.device.type == "cuda")
        self.loss_fn = feature_loss(cfg.loss)
        self.target = render_target(cfg.loss)
        self.horizon = input_window(cfg)
        """Frames either side of a sample's keyframe that its window streams (:func:`.checks.input_window`)."""
        self.scenes = source.lengths()
        if not self.scenes:
            raise ConfigError(f"no scenes of split {cfg.data.split!r} to train on")
        check_scenes_for_ranks(len(self.scenes), self.dist, cfg.data.split)

        torch.manual_seed(derive_seed(tc.seed, "init"))  # identical initial weights on every rank
        if model_factory is None:
            from langocc.model import LangOccNet

            model_factory = LangOccNet
        self.model = model_factory(cfg).to(self.device)
        if tc.density_init is not None:
            init_density_bias(self.model, tc.density_init)
        if tc.init_from and not resume:
            load_init_weights(self.model, Path(tc.init_from), self.extra_state.get("model_feature_space"))
        self.model = sync_batch_norm(self.model, self.dist, self.device, tc.sync_bn)
        self.ema = EMA(self.model, tc.ema_decay, tc.ema_ramp) if tc.ema else None
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        self.total_steps = self._total_steps()
        self.scheduler = scheduler_from_config(self.optimizer, tc, self.total_steps,
                                               lambda: [self.epoch_plan(e).n_steps for e in range(tc.epochs)])
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(derive_seed(tc.seed, self.dist.rank, "render"))
        torch.manual_seed(derive_seed(tc.seed, self.dist.rank, "global"))
        self.step = 0
        self.epoch = 0
        self.step_in_epoch = 0
        self.metrics = MetricsLog(self.run_dir, self.dist.is_main, tc.tensorboard, tc.tensorboard_image_every)
        self.preview = RenderPreview(cfg, source, self.epoch_plan(0).scene_order[0], reduce) if (
            self.dist.is_main and tc.tensorboard) else None
        """The rendered-vs-teacher picture of the TensorBoard log (rank 0: a keyframe of its own first scene)."""
        self.last_good: Optional[Path] = None
        if resume:
            self._resume()
        self.net = self.model
        if self.dist.enabled:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)

    @property
    def history(self) -> list[dict]:
        """The metric records of the run so far (those of the checkpoint it resumed from included)."""
        return self.metrics.history

    @property
    def metrics_path(self) -> Path:
        return self.metrics.path

    # ---- planning -------------------------------------------------------------------------------------------
    def epoch_plan(self, epoch: int) -> EpochPlan:
        """This rank's sample order of ``epoch`` (:func:`.stream.plan_epoch`)."""
        tc, dc = self.cfg.train, self.cfg.data
        return plan_epoch(self.scenes, seed=tc.seed, epoch=epoch, batch_size=tc.batch_size,
                          shuffle_buffer=dc.shuffle_buffer, rank=self.dist.rank, world_size=self.dist.world_size,
                          shuffle_scenes=dc.shuffle_scenes)

    def _total_steps(self) -> int:
        tc = self.cfg.train
        if tc.max_steps is not None:
            return int(tc.max_steps)
        total = sum(self.epoch_plan(e).n_steps for e in range(tc.epochs))
        if total == 0:
            raise ConfigError(f"no training steps: {sum(s.n_keyframes for s in self.scenes)} keyframes on "
                              f"{self.dist.world_size} rank(s) is less than train.batch_size={tc.batch_size}")
        return total

    def sample_builder(self, epoch: int) -> Callable[[SampleKey, list], TrainSample]:
        """``build(key, window) -> TrainSample`` for ``epoch``: ``window`` holds the keyframes t-W..t+W of the
        sample's keyframe t (W = :attr:`horizon`); rays, carving and augmentation are seeded by the sample's key."""
        dc, tc, cfg = self.cfg.data, self.cfg.train, self.cfg
        carving = carving_options(cfg) if cfg.loss.lidar_carving_weight > 0 else None
        depth = depth_options(cfg) if cfg.loss.depth_supervision_weight > 0 else None
        window = self.horizon

        def build(key: SampleKey, frames: list) -> TrainSample:
            rng = np.random.default_rng(derive_seed(tc.seed, epoch, key.scene_name, key.index, "rays"))
            previous = [frames[window - k] for k in range(1, dc.num_input_frames)]  # t-1, ... (clamped)
            frames = frames[window - dc.horizon:window + dc.horizon + 1]
            return build_sample(key, frames, horizon=dc.horizon, previous=previous, n_rays=dc.rays_per_sample,
                                source=dc.ray_source, image_size=tuple(cfg.model.image_size), rng=rng,
                                reduce=self.reduce, target=self.target, carving=carving, depth=depth,
                                **ray_limits(cfg),
                                augment=dc.augment, augment_rng=np.random.default_rng(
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
        check_resumable(state, self.cfg, self.dist.world_size, path)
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
        self.metrics.history = list(state.get("history", []))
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
        """Forward + render + the objective's terms for one batch; returns the scalar loss and per-batch
        statistics (``opacity``, ``density_mean``, ``carving_loss`` when that term is on, and ``finite``)."""
        cfg = self.cfg
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            out = self.net(batch.images, batch.K, batch.T_ego_cam, **frames_kwargs(cfg.data.num_input_frames),
                           **batch.augmentation_kwargs())
        density = out.density.float()
        # render.fast: from the factored feature volume (the dense [L, X, Y, Z] one is never formed); else the dense
        # reference (the head at every voxel, render_rays_reference)
        results = render_outputs(out, list(batch.origins), list(batch.directions), cfg.grid, cfg.render,
                                 training=training, generator=self.generator)
        if cfg.model.rgb_head:  # geometry baseline: the rays' colours (model.rgb_render, langocc.rgb_baseline)
            results = ray_colours(out, results, list(batch.origins), list(batch.directions), cfg.model, cfg.grid)
        loss = cfg.loss.weight * rendering_distillation(results, batch.targets, self.loss_fn)
        stats = {"opacity": float(torch.stack([rr.opacity.detach().mean() for rr in results]).mean()),
                 "density_mean": float(density.detach().mean())}
        if cfg.loss.lidar_carving_weight > 0 and batch.occupancy_target is not None:
            carve = lidar_carving(density, batch.occupancy_target, balance=cfg.loss.carving_balance)
            loss = loss + cfg.loss.lidar_carving_weight * carve
            stats["carving_loss"] = float(carve.detach())
        if cfg.loss.depth_supervision_weight > 0 and batch.depth_target is not None:
            n_now = batch.depth_target.shape[1]  # the centre keyframe's cameras come first
            depth_loss = lidar_depth(out.depth_prob[:, :n_now], batch.depth_target)
            loss = loss + cfg.loss.depth_supervision_weight * depth_loss
            stats["depth_loss"] = float(depth_loss.detach())
        # the fast renderer drops samples with non-finite transmittance, so a NaN volume can give a finite loss:
        # check the network outputs too
        stats["finite"] = bool(torch.isfinite(loss.detach())) and out.is_finite()
        return loss, stats

    def _optimizer_step(self, batch: Batch) -> tuple[float, float, dict]:
        """One step on ``batch``: loss, finite check (``TrainingDiverged`` naming the step and samples), backward,
        clipping, optimizer, scheduler, EMA. Returns (loss, gradient norm, the loss's stats)."""
        loss, stats = self.loss_of(batch)
        if not all_ranks_agree(stats.pop("finite"), self.dist):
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

    def _record(self, loss: float, grad_norm: float, stats: dict, n_rays: int, step_s: float, time_s: float,
                bar) -> None:
        """Log the step just taken (every ``log_every`` steps, the first and the last) and update the bar."""
        rate = n_rays * self.dist.world_size / max(step_s, 1e-9)
        if self.step % self.cfg.train.log_every == 0 or self.step == 1 or self.step == self.total_steps:
            mean = mean_over_ranks({"loss": loss, **stats}, self.dist)  # loss and stats: means over the ranks
            samples_rate = self.cfg.train.batch_size * self.dist.world_size / max(step_s, 1e-9)
            self.metrics.log({"step": self.step, "epoch": self.epoch, "loss": mean["loss"],
                              "lr": self.optimizer.param_groups[0]["lr"], "grad_norm": grad_norm,
                              "rays_per_s": rate, "samples_per_s": samples_rate, "step_s": step_s, "time_s": time_s,
                              **{k: mean[k] for k in stats}},
                             picture=None if self.preview is None else lambda: self.preview(self.model, self.device))
            if bar is not None and bar.disable:  # no terminal: one log line per record instead of a bar
                log.info("step %d/%d loss %.4f lr %.3g %.1f samples/s", self.step, self.total_steps, mean["loss"],
                         self.optimizer.param_groups[0]["lr"], samples_rate)
        if bar is not None:
            bar.update(1)
            bar.set_postfix({"loss": f"{loss:.4f}", "rays_s": f"{rate:,.0f}"})

    # ---- the loop -------------------------------------------------------------------------------------------
    def _run_epoch(self, bar, t_start: float, last_loss: float) -> tuple[bool, float]:
        """Steps of the current epoch from ``step_in_epoch`` on; returns (the run is done, the last step's loss:
        ``last_loss`` when the epoch had no step left)."""
        tc = self.cfg.train
        plan = self.epoch_plan(self.epoch)
        if plan.n_steps == 0:
            raise ConfigError(f"epoch {self.epoch} has no full batch (batch_size={tc.batch_size})")
        with planned_samples(plan, self.source.iter_keyframes, self.sample_builder(self.epoch), self.horizon,
                             skip=self.step_in_epoch * tc.batch_size, workers=self.cfg.data.workers,
                             prefetch=self.cfg.data.prefetch) as samples:
            t_step = time.time()
            for group in _batches(samples, tc.batch_size):
                batch = collate(group).to(self.device)
                last_loss, grad_norm, stats = self._optimizer_step(batch)
                self.step += 1
                self.step_in_epoch += 1
                dt = time.time() - t_step
                self._record(last_loss, grad_norm, stats, batch.n_rays, dt, time.time() - t_start, bar)
                if self.step % tc.checkpoint_every == 0:
                    self.save()
                t_step = time.time()  # checkpoint I/O is not part of the next step's rays/s
                if self.step >= self.total_steps:
                    return True, last_loss
        return False, last_loss

    def fit(self) -> TrainResult:
        tc = self.cfg.train
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.metrics.open(fresh=self.step == 0)
        bar = None
        if self.progress and self.dist.is_main:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True,
                       disable=None)
        t_start = time.time()
        stopped_by = "steps" if tc.max_steps is not None else "epochs"
        last_loss = float("nan")
        self.model.train()
        done = self.step >= self.total_steps
        while not done and (tc.max_steps is not None or self.epoch < tc.epochs):
            done, last_loss = self._run_epoch(bar, t_start, last_loss)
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
        self.metrics.close()
        if self.dist.enabled:
            dist.barrier()
        return TrainResult(self.run_dir, final, self.step, last_loss, self.metrics_path, stopped_by,
                           list(self.history))
