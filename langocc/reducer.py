"""Feature subspace learning (paper Sec. "Feature Subspace Learning"): a tied linear autoencoder U in R^{L x L'}.

Pure math (shapes: n prompts, L teacher dim, L' reduced dim)::

    t'  = normalize(t U)              reduce:      (n, L)  -> (n, L')
    t^  = normalize(t' U^T)           reconstruct: (n, L') -> (n, L)
    loss = 10 * mean_i arccos(<t_i, t^_i>)          (the authors scale the paper's mean arccos by 10)

U is initialised N(0, 0.1^2) and trained full-batch with Adam (lr 1e-3, <= 250 epochs). Stopping rules
(``stop_rule``, :func:`fit_reducer`), both stopping on a NaN loss and on loss < 1e-4:

* ``authors`` (their ``train_clip_reducer.py``): epoch e computes the loss L_e, steps, then counts
  ``c = c + 1 if |L_e - L_{e-1}| < 1e-4 else 0`` (L_{-1} = 1e4) and stops once c > 30, i.e. after 31 epochs in a
  row that changed the loss by less than 1e-4; the U returned is the one after that epoch's step. The arccos is
  not clamped (``clamp_cosine=False``).
* ``best``: stops once 30 epochs in a row did not lower the best loss by 1e-6; returns the U of the last finite
  loss, before its step; the cosine is clamped to [-1 + 1e-7, 1 - 1e-7] (finite gradient at |cos| = 1).

:class:`Reducer` wraps a fitted U with the teacher id, L, L' and the vocabulary hash it was fitted on;
``Reducer.load(path).reduce(x)`` reduces features (numpy or torch, last axis L) for the cache writer or the trainer.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from langocc.errors import ConfigError, DataError

ArrayLike = Union[np.ndarray, torch.Tensor]
LOSS_SCALE = 10.0
_COS_EPS = 1e-7


def reduce(t: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    """t' = normalize(t U): (..., L) x (L, L') -> (..., L'). Differentiable in t and U."""
    return F.normalize(t @ U, dim=-1)


def reconstruct(t_reduced: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    """t^ = normalize(t' U^T): (..., L') x (L, L') -> (..., L)."""
    return F.normalize(t_reduced @ U.T, dim=-1)


def reconstruction_cosine(t: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
    """cos(t, t^) per row (..., ) for unit-norm t."""
    return (F.normalize(t, dim=-1) * reconstruct(reduce(t, U), U)).sum(-1)


def reducer_loss(t: torch.Tensor, U: torch.Tensor, scale: float = LOSS_SCALE, clamp: bool = True) -> torch.Tensor:
    """scale * mean_i arccos(cos(t_i, t^_i)); with ``clamp`` the cosine is clamped to [-1 + 1e-7, 1 - 1e-7] (finite
    gradient), without it (the authors') a cosine rounded above 1 gives NaN."""
    cos = reconstruction_cosine(t, U)
    if clamp:
        cos = cos.clamp(-1 + _COS_EPS, 1 - _COS_EPS)
    return scale * torch.arccos(cos).mean()


STOP_RULES = ("authors", "best")
AUTHORS_PREV_LOSS = 1e4
"""The authors' initial "previous loss" of the |d loss| < delta counter."""


class EarlyStop:
    """The early-stopping test of ``rule`` (module docstring), fed one epoch's loss at a time: ``update(L_e)``
    returns ``"min_loss"`` / ``"plateau"`` when the fit stops at this epoch, else None.

    ``authors``: ``c = c + 1 if |L_e - L_{e-1}| < delta else 0`` (L_{-1} = 1e4), stop when c > patience.
    ``best``: stop when ``patience`` epochs in a row did not lower the best loss by 1e-6. Both stop when
    L_e < ``min_loss``.
    """

    def __init__(self, rule: str = "authors", min_loss: float = 1e-4, patience: int = 30, delta: float = 1e-4):
        if rule not in STOP_RULES:
            raise ValueError(f"unknown stop rule {rule!r} (known: {', '.join(STOP_RULES)})")
        self.rule, self.min_loss, self.patience, self.delta = rule, min_loss, patience, delta
        self.prev, self.count, self.best = AUTHORS_PREV_LOSS, 0, float("inf")

    def update(self, value: float) -> Optional[str]:
        if self.rule == "authors":
            self.count = self.count + 1 if abs(value - self.prev) < self.delta else 0
            self.prev = value
            if value < self.min_loss:
                return "min_loss"
            return "plateau" if self.count > self.patience else None
        if value < self.min_loss:
            return "min_loss"
        if value < self.best - 1e-6:
            self.best, self.count = value, 0
            return None
        self.count += 1
        return "plateau" if self.count >= self.patience else None


def stop_epoch(losses, rule: str = "authors", **kwargs) -> tuple[int, str]:
    """``(e, reason)``: the 0-based epoch at which :class:`EarlyStop` ends a fit whose epochs have the losses
    ``losses`` (``reason`` "epochs" and the last epoch when it never does)."""
    stop = EarlyStop(rule, **kwargs)
    for e, value in enumerate(losses):
        reason = stop.update(float(value))
        if reason is not None:
            return e, reason
    return len(losses) - 1, "epochs"


@dataclass
class FitResult:
    U: torch.Tensor  # (L, L') float32
    losses: list[float]  # per epoch
    stop_reason: str  # "epochs" | "min_loss" | "plateau" | "nan"


def fit_reducer(t: ArrayLike, dim: int, epochs: int = 250, lr: float = 1e-3, init_std: float = 0.1,
                seed: int = 0, min_loss: float = 1e-4, patience: int = 30, stop_rule: str = "authors",
                clamp_cosine: Optional[bool] = None, delta: float = 1e-4) -> FitResult:
    """Fit U (L, dim) on unit-norm text embeddings t (n, L) by full-batch Adam on :func:`reducer_loss`.

    Stops after ``epochs``, on a NaN loss, when the loss < ``min_loss``, or by ``stop_rule`` (module docstring):
    ``authors`` after ``patience + 1`` epochs in a row with ``|L_e - L_{e-1}| < delta``, ``best`` after
    ``patience`` epochs without a 1e-6 improvement. ``clamp_cosine`` (None: False for ``authors``, True for
    ``best``) clamps the cosine inside the arccos. On a NaN loss the last finite U is returned. Deterministic for
    a given seed. ``losses`` holds the loss of every epoch run (before its step).
    """
    if stop_rule not in STOP_RULES:
        raise ValueError(f"unknown stop rule {stop_rule!r} (known: {', '.join(STOP_RULES)})")
    clamp = (stop_rule == "best") if clamp_cosine is None else bool(clamp_cosine)
    t = torch.as_tensor(np.asarray(t) if not isinstance(t, torch.Tensor) else t, dtype=torch.float32)
    if t.ndim != 2:
        raise ValueError(f"text embeddings must be (n, L), got {tuple(t.shape)}")
    if not 1 <= dim <= t.shape[1]:
        raise ValueError(f"reduced dim {dim} must be in 1..L={t.shape[1]}")
    t = F.normalize(t, dim=-1)
    g = torch.Generator().manual_seed(seed)
    U = (torch.randn(t.shape[1], dim, generator=g) * init_std).requires_grad_(True)
    opt = torch.optim.Adam([U], lr=lr)
    stop = EarlyStop(stop_rule, min_loss=min_loss, patience=patience, delta=delta)
    if stop_rule == "authors":
        return _fit_authors(t, U, opt, epochs, stop, clamp)
    losses: list[float] = []
    reason = "epochs"
    last_good = U.detach().clone()
    for _ in range(epochs):
        opt.zero_grad()
        loss = reducer_loss(t, U, clamp=clamp)
        value = float(loss.detach())
        if not np.isfinite(value):
            reason = "nan"
            break
        losses.append(value)
        last_good = U.detach().clone()
        stopped = stop.update(value)
        if stopped is not None:
            reason = stopped
            break
        loss.backward()
        opt.step()
    else:
        with torch.no_grad():
            value = float(reducer_loss(t, U, clamp=clamp))
        if np.isfinite(value):
            losses.append(value)
            last_good = U.detach().clone()
    return FitResult(U=last_good, losses=losses, stop_reason=reason)


def _fit_authors(t: torch.Tensor, U: torch.Tensor, opt: torch.optim.Optimizer, epochs: int, stop: EarlyStop,
                 clamp: bool) -> FitResult:
    """The authors' loop: loss, NaN check, step, then the stop test (module docstring)."""
    losses: list[float] = []
    reason = "epochs"
    last_finite = U.detach().clone()
    for _ in range(epochs):
        loss = reducer_loss(t, U, clamp=clamp)
        value = float(loss.detach())
        if not np.isfinite(value):
            reason = "nan"
            break
        losses.append(value)
        loss.backward()
        opt.step()
        opt.zero_grad()
        if bool(torch.isfinite(U).all()):
            last_finite = U.detach().clone()
        stopped = stop.update(value)
        if stopped is not None:
            reason = stopped
            break
    return FitResult(U=last_finite, losses=losses, stop_reason=reason)


@dataclass
class Reducer:
    """A fitted U with its provenance. ``reduce(x)``: normalize(x U) on the last axis."""

    U: np.ndarray  # (L, L') float32
    teacher_id: str
    vocabulary_hash: str
    info: dict = field(default_factory=dict)

    @property
    def L(self) -> int:
        return int(self.U.shape[0])

    @property
    def dim(self) -> int:
        """L'."""
        return int(self.U.shape[1])

    @property
    def reducer_id(self) -> str:
        """``<L'>-<sha256 of U and teacher id, 12 hex>``."""
        h = hashlib.sha256(np.ascontiguousarray(self.U, np.float32).tobytes() + self.teacher_id.encode())
        return f"{self.dim}-{h.hexdigest()[:12]}"

    def check_input(self, teacher_id: str, L: int, what: str = "features") -> None:
        """ConfigError unless (teacher_id, L) is the space this reducer was fitted in."""
        if L != self.L:
            raise ConfigError(f"reducer {self.reducer_id} maps L={self.L} but the {what} have L={L}")
        if teacher_id != self.teacher_id:
            raise ConfigError(f"reducer {self.reducer_id} was fitted on teacher {self.teacher_id}, not {teacher_id}")

    def reduce(self, x: ArrayLike) -> ArrayLike:
        """normalize(x U) over the last axis; numpy in -> numpy (float32), torch in -> torch (x's dtype/device)."""
        if x.shape[-1] != self.L:
            raise ConfigError(f"reducer {self.reducer_id} expects L={self.L}, got features with L={x.shape[-1]}")
        if isinstance(x, torch.Tensor):
            return reduce(x, torch.as_tensor(self.U, dtype=x.dtype, device=x.device))
        y = np.asarray(x, np.float32) @ self.U
        return (y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)).astype(np.float32)

    def reconstruct(self, x_reduced: ArrayLike) -> ArrayLike:
        """normalize(x' U^T)."""
        if isinstance(x_reduced, torch.Tensor):
            return reconstruct(x_reduced, torch.as_tensor(self.U, dtype=x_reduced.dtype, device=x_reduced.device))
        y = np.asarray(x_reduced, np.float32) @ self.U.T
        return (y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-12)).astype(np.float32)

    def to_json(self) -> dict:
        return {"reducer_id": self.reducer_id, "teacher_id": self.teacher_id, "L": self.L, "L_reduced": self.dim,
                "vocabulary_hash": self.vocabulary_hash, **self.info}

    def save(self, path: Union[str, Path]) -> Path:
        """Write ``path`` (torch: U + metadata) and ``path.json`` (metadata), atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
        torch.save({"format": "langocc-reducer", "version": 1, "U": torch.from_numpy(np.ascontiguousarray(self.U)),
                    **self.to_json()}, tmp)
        os.replace(tmp, path)
        side = path.with_name(path.name + ".json")
        tmp = side.with_name(f"{side.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")
        os.replace(tmp, side)
        return path

    @classmethod
    def load(cls, path: Union[str, Path]) -> "Reducer":
        """Read a file written by :meth:`save` (DataError if it is not one)."""
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a data error
            raise DataError(f"{path}: not a readable reducer file ({type(exc).__name__})") from exc
        if not isinstance(d, dict) or d.get("format") != "langocc-reducer":
            raise DataError(f"{path}: not a langocc reducer (written by `langocc fit-reducer`)")
        U = d["U"].numpy().astype(np.float32)
        if U.shape != (d["L"], d["L_reduced"]):
            raise DataError(f"{path}: U has shape {U.shape}, header says ({d['L']}, {d['L_reduced']})")
        info = {k: v for k, v in d.items()
                if k not in ("format", "version", "U", "reducer_id", "teacher_id", "L", "L_reduced", "vocabulary_hash")}
        r = cls(U=U, teacher_id=d["teacher_id"], vocabulary_hash=d["vocabulary_hash"], info=info)
        if r.reducer_id != d["reducer_id"]:
            raise DataError(f"{path}: reducer id {d['reducer_id']} does not match its U (file modified)")
        return r
