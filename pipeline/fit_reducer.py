"""``langocc fit-reducer``: fit the feature-subspace reducer U on a cache's vocabulary text embeddings.

Reads ``text_embeddings.arrow`` of an un-reduced cache (P prompts x L), fits U (L x L') with
:func:`langocc.reducer.fit_reducer` (Adam lr 1e-3, <= 250 epochs, early stop by ``--stop-rule``), and saves ``R.pt`` + ``R.pt.json``
(teacher id, L, L', vocabulary hash, fit record) and a loss-curve PNG ``R.pt.png``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from langocc.errors import ConfigError
from langocc.reducer import STOP_RULES, Reducer, fit_reducer, reconstruction_cosine

log = logging.getLogger(__name__)


@dataclass
class FitReducerConfig:
    """Options of ``langocc fit-reducer``."""

    cache_dir: str
    """An un-reduced feature cache (its text table is the training set)."""
    out: str
    """Reducer file to write (``.pt``)."""
    dim: int = 128
    """L'."""
    epochs: int = 250
    """Maximum full-batch Adam epochs."""
    lr: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Seed of U's N(0, 0.1) initialisation."""
    stop_rule: str = "authors"
    """Early stop (:mod:`langocc.reducer`): authors (31 epochs in a row with |d loss| < 1e-4, arccos unclamped) |
    best (30 epochs without a 1e-6 improvement, cosine clamped)."""


@dataclass
class FitReducerReport:
    reducer: Reducer
    path: Path
    seconds: float
    epochs: int
    stop_reason: str
    vocab_cosine_mean: float
    vocab_cosine_min: float


def run_fit_reducer(cfg: FitReducerConfig, plot: bool = True) -> FitReducerReport:
    from langocc.pipeline.feature_cache import FeatureCache

    cache = FeatureCache(cfg.cache_dir)
    if cache.meta.reducer_id is not None:
        raise ConfigError(f"{cfg.cache_dir} is already reduced (reducer {cache.meta.reducer_id}); fit on an "
                          "un-reduced cache")
    text = cache.text_embeddings()
    L = text.embeddings.shape[1]
    if not 1 <= cfg.dim <= L:
        raise ConfigError(f"--dim {cfg.dim} must be in 1..L={L}")
    if cfg.stop_rule not in STOP_RULES:
        raise ConfigError(f"--stop-rule must be one of {', '.join(STOP_RULES)}, got {cfg.stop_rule!r}")
    t0 = time.perf_counter()
    fit = fit_reducer(text.embeddings, cfg.dim, epochs=cfg.epochs, lr=cfg.lr, seed=cfg.seed, stop_rule=cfg.stop_rule)
    seconds = time.perf_counter() - t0
    cos = reconstruction_cosine(torch.from_numpy(text.embeddings), fit.U).numpy()
    reducer = Reducer(U=fit.U.numpy().astype(np.float32), teacher_id=cache.meta.teacher_id,
                      vocabulary_hash=cache.meta.vocabulary_hash,
                      info={"fit": {"epochs": len(fit.losses), "stop_reason": fit.stop_reason,
                                    "stop_rule": cfg.stop_rule, "lr": cfg.lr,
                                    "seed": cfg.seed, "final_loss": fit.losses[-1] if fit.losses else None,
                                    "vocab_cosine_mean": float(cos.mean()), "vocab_cosine_min": float(cos.min()),
                                    "n_prompts": int(len(text.prompts)), "seconds": round(seconds, 3),
                                    "cache": str(Path(cfg.cache_dir).resolve())}})
    path = reducer.save(cfg.out)
    if plot:
        _plot_losses(fit.losses, Path(str(path) + ".png"), reducer)
    log.info("reducer %s: %d epochs (%s), vocabulary cosine mean %.4f", reducer.reducer_id, len(fit.losses),
             fit.stop_reason, cos.mean())
    return FitReducerReport(reducer, path, seconds, len(fit.losses), fit.stop_reason, float(cos.mean()),
                            float(cos.min()))


def _plot_losses(losses: list[float], path: Path, reducer: Reducer) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.plot(np.arange(1, len(losses) + 1), losses)
    ax.set_xlabel("epoch")
    ax.set_ylabel("10 x mean arccos(t, t^)")
    ax.set_title(f"reducer L={reducer.L} -> L'={reducer.dim}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
