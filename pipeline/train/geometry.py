"""Does geometry emerge from feature rendering? Geometric IoU of a trained density against Occ3D GT, and baselines.

Occ3D definition (as :mod:`langocc.metrics.occupancy`): within ``mask_camera``, GT occupied = classes 0..16, free
= 17; predicted occupied = ``density >= tau`` at the Occ3D voxel centres (trilinear ``model.query``). The model is
scored for every tau of a sweep; the report gives the IoU at the configured tau and the best over the sweep.

Baselines that never look at the images (so the model must beat them to show it learned geometry from rendering):

* ``all_occupied``: every voxel occupied (a constant density above any threshold);
* ``height``: occupied iff the voxel's z index <= k, best k (a flat-world prior: the ground and everything low);
* ``train_prior``: the per-voxel occupancy frequency over the *training* keyframes, thresholded at the best
  constant (the best input-independent predictor of the 3D layout in ego(t0)).

The best of the three is "the best constant-threshold baseline".

Depth (a diagnostic of where rays stop; the LiDAR is used for scoring only, never in training): for every scored
keyframe, ``depth_rays`` LiDAR-projected rays of its own cameras are rendered from the model's outputs and the
expected termination distance ``d = (sum_i w_i t_i) / (sum_i w_i)`` is compared with the LiDAR distance ``d*``:
``abs_rel = |d - d*| / d*`` (median over rays) and ``delta_1.25`` = share of rays with ``max(d / d*, d* / d) < 1.25``
(the usual depth-accuracy threshold), plus the mean opacity ``sum_i w_i``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from langocc.geometry import voxel_centres
from langocc.metrics.occupancy import FREE_CLASS

log = logging.getLogger(__name__)

OCC3D_BOUNDS = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_SHAPE = (200, 200, 16)
DEFAULT_TAUS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Density thresholds of the sweep (log-spaced at the low end: a density that started transparent stays small)."""


def occ3d_voxel_centres(bounds=OCC3D_BOUNDS, shape=OCC3D_SHAPE) -> np.ndarray:
    """(X*Y*Z, 3) float32 centres ``min + (idx + 0.5) * voxel_size`` in [x, y, z] index order (C order)."""
    return voxel_centres(bounds, shape).reshape(-1, 3).astype(np.float32)


@dataclass
class IoUCounts:
    """TP / FP / FN summed over keyframes (IoU computed once from the sums, as Occ3D does)."""

    tp: float = 0.0
    fp: float = 0.0
    fn: float = 0.0

    def add(self, pred_occ: np.ndarray, gt_occ: np.ndarray) -> None:
        self.tp += float(np.sum(pred_occ & gt_occ))
        self.fp += float(np.sum(pred_occ & ~gt_occ))
        self.fn += float(np.sum(~pred_occ & gt_occ))

    @property
    def iou(self) -> float:
        d = self.tp + self.fp + self.fn
        return self.tp / d if d else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")


def forward_keyframe(model, cfg, kf, device: str = "cpu", grey: bool = False, previous=()):
    """The network's :class:`~langocc.model.VoxelOutputs` for one cached keyframe's cameras at ``cfg.model.image_size``
    (``grey``: every pixel 0.5 instead of the images, for image-dependence checks); ``previous``: its keyframes
    t-1, ... the encoder also sees (``data.num_input_frames``)."""
    from langocc.pipeline.formats.model_input import frames_kwargs, model_input_tensors

    x, K, T = model_input_tensors(kf, tuple(cfg.model.image_size), previous)
    if grey:
        x = torch.full_like(x, 0.5)
    return model(x.to(device), K.to(device), T.to(device), **frames_kwargs(1 + len(previous)))


@dataclass
class GeometryReport:
    """Geometric IoU of the model per tau and of the baselines, on ``n_keyframes`` keyframes of ``split``."""

    split: str
    n_keyframes: int
    taus: list[float]
    model_iou: list[float]
    tau: float
    iou_at_tau: float
    baselines: dict[str, dict] = field(default_factory=dict)
    depth: dict = field(default_factory=dict)

    @property
    def best_model(self) -> tuple[float, float]:
        i = int(np.nanargmax(self.model_iou))
        return self.taus[i], self.model_iou[i]

    @property
    def best_baseline(self) -> tuple[str, float]:
        name = max(self.baselines, key=lambda k: self.baselines[k]["iou"])
        return name, self.baselines[name]["iou"]

    def to_dict(self) -> dict:
        bt, bi = self.best_model
        name, base = self.best_baseline
        return {"split": self.split, "n_keyframes": self.n_keyframes, "tau": self.tau, "iou_at_tau": self.iou_at_tau,
                "best_tau": bt, "best_iou": bi, "sweep": dict(zip(self.taus, self.model_iou)),
                "baselines": self.baselines, "best_baseline": name, "best_baseline_iou": base, "depth": self.depth}


def depth_errors(expected_depth: np.ndarray, opacity: np.ndarray, lidar_distance: np.ndarray) -> dict:
    """Rendered vs LiDAR distance along the rays: median ``|d - d*| / d*`` and the share with
    ``max(d / d*, d* / d) < 1.25``, where ``d = expected_depth / opacity`` (rays with opacity 0 count as wrong)."""
    if expected_depth.size == 0:
        return {"abs_rel_median": float("nan"), "delta_1.25": float("nan"), "opacity_mean": float("nan"), "n_rays": 0}
    ok = (opacity > 0) & np.isfinite(lidar_distance) & (lidar_distance > 0)
    d, ref = expected_depth[ok] / opacity[ok], lidar_distance[ok]
    rel = np.full(expected_depth.shape, np.inf)
    ratio = np.full(expected_depth.shape, np.inf)
    rel[ok] = np.abs(d - ref) / ref
    ratio[ok] = np.maximum(d / ref, ref / np.maximum(d, 1e-12))
    return {"abs_rel_median": float(np.median(rel)), "delta_1.25": float((ratio < 1.25).mean()),
            "opacity_mean": float(opacity.mean()), "n_rays": int(rel.size)}


def _gt_by_token(mcap_dir: Path, scene_names: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """sample token -> (gt occupied bool (X,Y,Z), mask_camera bool) from the MCAPs of the given scenes."""
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    out = {}
    wanted = set(scene_names)
    for path in list_scenes(str(mcap_dir)):
        if Path(path).stem not in wanted:
            continue
        with open_scene(path) as scene:
            for kf in scene.keyframes():
                if kf.occ is None:
                    raise ValueError(f"{path}: no Occ3D labels (ingest with --occ3d)")
                out[kf.sample_token] = (kf.occ.semantics != FREE_CLASS, kf.occ.mask_camera.astype(bool))
    return out


def _train_prior(mcap_dir: Path, train_scenes: Sequence[str]) -> Optional[np.ndarray]:
    gts = _gt_by_token(mcap_dir, train_scenes)
    if not gts:
        return None
    occ = np.zeros(OCC3D_SHAPE, np.float64)
    for gt_occ, _ in gts.values():
        occ += gt_occ
    return occ / len(gts)


@torch.no_grad()
def geometry_report(checkpoint: Path, cache_dir: Path, mcap_dir: Path, split: str = "val",
                    taus: Sequence[float] = DEFAULT_TAUS, tau: float = 0.5, device: str = "cpu",
                    use_ema: bool = True, max_keyframes: Optional[int] = None, depth_rays: int = 1024,
                    seed: int = 0) -> GeometryReport:
    """Score a checkpoint's density on the keyframes of ``split`` (see the module docstring)."""
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.formats.checkpoint import load_model
    from langocc.pipeline.formats.model_input import input_keyframes
    from langocc.pipeline.train.batch import draw_rays
    from langocc.rendering import render_outputs

    model, cfg, _ = load_model(Path(checkpoint), use_ema=use_ema)
    model.to(device)
    cache = FeatureCache(cache_dir)
    scenes = [e for e in cache.scenes() if e.split == split]
    train_scenes = [e.scene_name for e in cache.scenes() if e.split != split]
    gts = _gt_by_token(mcap_dir, [e.scene_name for e in scenes])
    centres = torch.from_numpy(occ3d_voxel_centres()).to(device)
    taus = [float(t) for t in taus]
    counts = [IoUCounts() for _ in taus]
    at_tau = IoUCounts()
    z_idx = np.broadcast_to(np.arange(OCC3D_SHAPE[2]), OCC3D_SHAPE)
    height = [IoUCounts() for _ in range(OCC3D_SHAPE[2])]
    every = IoUCounts()
    prior = _train_prior(mcap_dir, train_scenes)
    prior_levels = np.round(np.arange(0.05, 1.0, 0.05), 2)
    prior_counts = [IoUCounts() for _ in prior_levels]
    rng = np.random.default_rng(seed)
    depth_parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    n = 0
    for entry in scenes:
        keyframes = cache.load_scene(entry).keyframes
        for i, kf in enumerate(keyframes):
            if max_keyframes is not None and n >= max_keyframes:
                break
            gt_occ, mask = gts[kf.sample_token]
            previous = input_keyframes(keyframes, i, cfg.data.num_input_frames)[1:]
            out = forward_keyframe(model, cfg, kf, device, previous=previous)
            dens = model.query(centres[None], out)[0][0].float().cpu().numpy().reshape(OCC3D_SHAPE)
            if depth_rays > 0 and any(c.ray_uv is not None and len(c.ray_uv) for c in kf.cameras):
                r = draw_rays([kf], kf, 0, depth_rays, "lidar", rng)
                rr = render_outputs(out, [torch.from_numpy(r["origins"]).to(device)],
                                    [torch.from_numpy(r["directions"]).to(device)], cfg.grid, cfg.render,
                                    training=False)[0]
                depth_parts.append((rr.depth.float().cpu().numpy(), rr.opacity.float().cpu().numpy(),
                                    np.asarray(r["ray_distance"], np.float64)))
            g, m = gt_occ[mask], mask
            for c, t in zip(counts, taus):
                c.add(dens[m] >= t, g)
            at_tau.add(dens[m] >= tau, g)
            for k, c in enumerate(height):
                c.add(z_idx[m] <= k, g)
            every.add(np.ones_like(g), g)
            if prior is not None:
                for c, lv in zip(prior_counts, prior_levels):
                    c.add(prior[m] >= lv, g)
            n += 1
    baselines = {"all_occupied": {"iou": every.iou}}
    kbest = int(np.nanargmax([c.iou for c in height]))
    baselines["height"] = {"iou": height[kbest].iou, "max_z_index": kbest}
    if prior is not None:
        pbest = int(np.nanargmax([c.iou for c in prior_counts]))
        baselines["train_prior"] = {"iou": prior_counts[pbest].iou, "threshold": float(prior_levels[pbest])}
    depth = depth_errors(*(np.concatenate(p) for p in zip(*depth_parts))) if depth_parts else {}
    return GeometryReport(split, n, taus, [c.iou for c in counts], tau, at_tau.iou, baselines, depth)
