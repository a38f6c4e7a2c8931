"""Training checkpoints: one ``.pt`` file holding everything needed to continue exactly or to run inference.

Layout of ``RUN_DIR``::

    RUN_DIR/checkpoints/step_0000500.pt   every ``train.checkpoint_every`` steps (the newest ``keep`` are kept)
    RUN_DIR/checkpoints/last.pt           the newest good checkpoint (same content as the newest step file)
    RUN_DIR/checkpoint.pt                 the final checkpoint of a finished run (what ``langocc evaluate`` reads)

A checkpoint dict has: ``format`` (CHECKPOINT_FORMAT), ``step``, ``epoch``, ``step_in_epoch``, ``model``
(state dict), ``ema`` (state dict or None), ``optimizer``, ``scheduler``, ``rng`` (torch CPU / CUDA / render
generator states), ``config`` (the whole resolved ExperimentConfig as a dict), ``cache`` (teacher id, feature dim,
reducer id of the training cache) and ``reducer`` (path and id of the on-the-fly reducer, or None).

Every write goes to ``<name>.tmp-<pid>`` first and is moved into place with ``os.replace``: a crash never leaves
a half-written checkpoint, and the previous one stays valid. A checkpoint is serialised once: ``last.pt`` and the
final ``checkpoint.pt`` are hard links to the step file of the same state (a copy where the filesystem has no hard
links), so a run's end costs one file on disk instead of three (e.g. 180 MB instead of 540 MB at the ``tiny``
preset: ResNet-18 weights, EMA and Adam moments).
"""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import Any, Optional

import torch

from langocc.errors import DataError

CHECKPOINT_FORMAT = "langocc-checkpoint-v1"
_STEP_RE = re.compile(r"^step_(\d+)\.pt$")


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary name beside ``path``, then ``os.replace`` (atomic on one filesystem)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_link(src: Path, dst: Path) -> None:
    """Make ``dst`` name the same file as ``src`` (a hard link; a copy where links are not supported), atomically:
    linked or copied to ``<dst>.tmp-<pid>``, then ``os.replace``. Files are never written in place here, so the
    two names cannot diverge."""
    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(f"{dst.name}.tmp-{os.getpid()}")
    try:
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:  # no hard links on this filesystem (or across filesystems)
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_checkpoint(state: dict, run_dir: Path, keep: int = 3) -> Path:
    """Write ``state`` as ``checkpoints/step_<step>.pt``, make ``checkpoints/last.pt`` name it (:func:`atomic_link`);
    prune older step files."""
    ckdir = checkpoint_dir(run_dir)
    state = dict(state, format=CHECKPOINT_FORMAT)
    path = ckdir / f"step_{int(state['step']):07d}.pt"
    atomic_torch_save(state, path)
    atomic_link(path, ckdir / "last.pt")
    steps = sorted((int(m.group(1)), p) for p in ckdir.iterdir() if (m := _STEP_RE.match(p.name)))
    for _, old in steps[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path, map_location: Any = "cpu", mmap: bool = False) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`; a missing, truncated or foreign file is a DataError.
    ``mmap``: map the tensors' storage instead of reading it (for a caller that needs only the config)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False, mmap=mmap)
    except Exception as exc:  # torch raises several types for truncated / non-zip files
        raise DataError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise DataError(f"{path}: not a langocc checkpoint (expected format {CHECKPOINT_FORMAT})")
    return state


def latest_checkpoint(run_dir: Path) -> Optional[Path]:
    """``checkpoints/last.pt`` if present, else the highest ``step_*.pt``, else None."""
    ckdir = checkpoint_dir(run_dir)
    if (ckdir / "last.pt").is_file():
        return ckdir / "last.pt"
    if not ckdir.is_dir():
        return None
    steps = sorted((int(m.group(1)), p) for p in ckdir.iterdir() if (m := _STEP_RE.match(p.name)))
    return steps[-1][1] if steps else None


def load_model(path: Path, map_location: Any = "cpu", use_ema: bool = True):
    """Inference helper: ``(model, config, checkpoint)`` from a checkpoint (EMA weights when present and asked for).

    The architecture comes from the checkpoint's own config; the model is returned in eval mode. The backbone is
    built without its ImageNet weights (the checkpoint's replace them), so no weights file or package is read.
    """
    import dataclasses

    from langocc.config import config_from_dict
    from langocc.model import LangOccNet

    state = load_checkpoint(path, map_location=map_location)
    cfg = config_from_dict(state["config"])
    model = LangOccNet(dataclasses.replace(cfg.model, pretrained=False, backbone_weights=None), cfg.grid)
    weights = state["ema"] if (use_ema and state.get("ema") is not None) else state["model"]
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise DataError(f"{path}: weights do not fit the architecture of its config ({str(exc).splitlines()[0]})")
    model.eval()
    return model, cfg, state
