"""``train_from_cache``: everything ``langocc train`` does, as one library call.

1. open the cache (manifest + schema checks) and the optional reducer, and fit them to the config:
   ``model.feature_dim`` = the cache's L, or L' when a reducer maps the (full-L) cache on the fly; a reducer that
   does not match the cache's teacher / L, or a second reducer on an already reduced cache, is a ConfigError;
2. check that the cache holds what the config asks for (scenes of ``data.split``, LiDAR-projected rays for
   ``data.ray_source=lidar``);
3. write the resolved config to ``RUN_DIR/config.yaml`` (atomically) and train (:class:`.trainer.Trainer`).

The checkpoint carries the cache identity and the reducer itself (U and provenance), so evaluation needs nothing
but the checkpoint and a cache of the same teacher.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import shutil
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import yaml

from langocc.config import ExperimentConfig, config_to_dict
from langocc.errors import ConfigError, DataError
from langocc.losses import RGB_LOSSES
from langocc.pipeline.feature_cache import FeatureCache

from .source import CacheSource
from .trainer import Trainer, TrainResult

log = logging.getLogger(__name__)


def write_config(cfg: ExperimentConfig, path: Path) -> None:
    """The resolved config as YAML (loadable with ``--config path``), written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text("# resolved config of this run (langocc train --config this-file ... reproduces it)\n"
                   + yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    os.replace(tmp, path)


def fit_config_to_cache(cfg: ExperimentConfig, cache: FeatureCache, reducer=None) -> tuple[ExperimentConfig, dict]:
    """The config with ``model.feature_dim`` set from the cache / reducer (and ``data.rays_per_sample`` from
    ``data.rays_per_sample_reduced`` when the features are reduced), and the extra checkpoint state."""
    meta = cache.meta
    if reducer is not None:
        if meta.reducer_id is not None:
            if reducer.reducer_id != meta.reducer_id:
                raise ConfigError(f"{cache.cache_dir} is already reduced by reducer {meta.reducer_id}; "
                                  f"--reducer {reducer.reducer_id} differs (drop --reducer or use a full cache)")
            reducer = None  # the cache holds reduced features already
        else:
            reducer.check_input(meta.teacher_id, meta.feature_dim, what=f"cache {cache.cache_dir} features")
    dim = reducer.dim if reducer is not None else meta.feature_dim
    if cfg.loss.name in RGB_LOSSES and not cfg.model.rgb_head:
        raise ConfigError(f"loss.name={cfg.loss.name} needs model.rgb_head: true")
    if cfg.model.rgb_head and cfg.loss.name not in RGB_LOSSES:
        raise ConfigError("model.rgb_head: true renders colours; use loss.name=rgb_l1 (the authors') or rgb_mse")
    if cfg.model.feature_dim != dim:
        log.info("model.feature_dim %d -> %d (from the %s)", cfg.model.feature_dim, dim,
                 "reducer" if reducer is not None else "cache")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, feature_dim=int(dim)))
    reduced = reducer is not None or meta.reducer_id is not None
    if reduced and cfg.data.rays_per_sample_reduced is not None:
        log.info("data.rays_per_sample %d -> %d (data.rays_per_sample_reduced: the model learns reduced features)",
                 cfg.data.rays_per_sample, cfg.data.rays_per_sample_reduced)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data,
                                                                rays_per_sample=cfg.data.rays_per_sample_reduced))
    extra = {
        "cache": {"teacher_id": meta.teacher_id, "teacher_version": meta.teacher_version,
                  "feature_dim": meta.feature_dim, "teacher_dim": meta.teacher_dim, "reducer_id": meta.reducer_id,
                  "image_size": list(meta.image_size), "cache_dir": str(Path(cache.cache_dir).resolve())},
        "reducer": None if reducer is None else {**reducer.to_json(), "U": torch.from_numpy(np.asarray(reducer.U))},
        "model_feature_space": {"teacher_id": meta.teacher_id, "dim": int(dim),
                                "reducer_id": reducer.reducer_id if reducer is not None else meta.reducer_id},
    }
    return cfg, extra


def check_cache_fits(cfg: ExperimentConfig, source: CacheSource) -> None:
    """DataError / ConfigError when the cache lacks what the config needs (checked on the first keyframe)."""
    if cfg.data.horizon < 0 or cfg.data.rays_per_sample < 1:
        raise ConfigError(f"data.horizon must be >= 0 and data.rays_per_sample >= 1, got {cfg.data.horizon}, "
                          f"{cfg.data.rays_per_sample}")
    first = source.lengths()[0].scene_name
    kf = next(iter(source.iter_keyframes(first)), None)
    if kf is None:
        raise DataError(f"{source.cache.cache_dir}: scene {first} has no keyframes")
    if cfg.data.ray_source == "lidar" and sum(len(c.ray_uv) for c in kf.cameras) == 0:
        raise DataError(f"{source.cache.cache_dir}: keyframe {kf.sample_token} has no LiDAR-projected ray pixels "
                        f"(cache extracted without LiDAR?); train with --set data.ray_source=grid")


def fit_to_cache_and_reducer(cfg: ExperimentConfig, cache: FeatureCache, reducer_path: Optional[Path] = None):
    """``(cfg, extra, reduce_fn)``: :func:`fit_config_to_cache` with the reducer at ``reducer_path`` (if any), its
    path recorded in the extra checkpoint state, and the on-the-fly reduction (None when the cache needs none)."""
    reducer = None
    if reducer_path is not None:
        from langocc.reducer import Reducer

        reducer = Reducer.load(reducer_path)
    cfg, extra = fit_config_to_cache(cfg, cache, reducer)
    reduce_fn = None
    if extra["reducer"] is not None:
        extra["reducer"]["path"] = str(Path(reducer_path).resolve())
        reduce_fn = reducer.reduce
    return cfg, extra, reduce_fn


RUN_FILES = ("checkpoint.pt", "checkpoints", "metrics.jsonl", "loss.png", "tensorboard", "config.yaml")
"""What a run writes into its folder: a folder holding any of the first three holds a run."""


def claim_run_dir(run_dir: Path, *, resume: bool, overwrite: bool) -> None:
    """Refuse to start a new run over an existing one unless told which: ``resume`` continues it, ``overwrite``
    deletes its files (:data:`RUN_FILES`; anything else in the folder stays) so the new run starts clean."""
    run_dir = Path(run_dir)
    held = [name for name in RUN_FILES[:3] if (run_dir / name).exists()]
    if resume or not held:
        return
    if not overwrite:
        raise ConfigError(f"{run_dir}: already holds a run ({', '.join(held)}); pass --resume to continue it or "
                          f"--overwrite to start it again")
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun one process deletes
        for name in RUN_FILES:
            path = run_dir / name
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            elif path.exists():
                path.unlink(missing_ok=True)
        log.info("--overwrite: removed the previous run's files from %s", run_dir)


def train_from_cache(cfg: ExperimentConfig, cache_dir: Path, run_dir: Path, *, reducer_path: Optional[Path] = None,
                     resume: bool = False, overwrite: bool = False, progress: bool = False) -> TrainResult:
    """Train ``cfg`` on the cache at ``cache_dir`` into ``run_dir`` (see the module docstring); a ``run_dir`` that
    already holds a run needs ``resume`` or ``overwrite`` (:func:`claim_run_dir`)."""
    cache = FeatureCache(cache_dir)
    cfg, extra, reduce_fn = fit_to_cache_and_reducer(cfg, cache, reducer_path)
    source = CacheSource(cache, cfg.data.split)
    check_cache_fits(cfg, source)
    run_dir = Path(run_dir)
    claim_run_dir(run_dir, resume=resume, overwrite=overwrite)
    trainer = Trainer(cfg, source, run_dir, reduce=reduce_fn, extra_state=extra, resume=resume, progress=progress)
    if trainer.dist.is_main:
        write_config(cfg, run_dir / "config.yaml")
    return trainer.fit()
