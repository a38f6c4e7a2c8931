"""``langocc evaluate``: zero-shot semantic occupancy (Occ3D) and open-vocabulary retrieval (POP-3D) of a checkpoint.

For every keyframe of the chosen split of the feature cache:

1. model input = the cache's images, K and T_ego0_cam of that keyframe, exactly as in training; one forward pass
   gives density and language voxels (:mod:`langocc.pipeline.eval_inference`);
2. **occupancy**: the model is queried (trilinear) at the Occ3D voxel centres; each voxel takes the Occ3D class of
   its most similar vocabulary prompt (background / sky -> 0 'others'), and 17 'free' where density < tau; the
   confusion matrix against the MCAP's Occ3D labels (mask_camera) is summed over the split for tau and for every
   tau of the sweep (:mod:`langocc.metrics.occupancy`). The ground-height baseline and the teacher projected
   onto the keyframe's LiDAR sweep (:mod:`langocc.pipeline.eval_baselines`) are scored on the same voxels, and
   so is the diagnostic "ours at the ground-truth geometry": the model's labels at the voxels the labels call
   occupied, free elsewhere (it reads the labels' geometry, so it is no method: it says how much of the mIoU is
   lost to the semantics alone);
3. **retrieval** (when a POP-3D folder is given and the keyframe is in it): the LiDAR sweep (MCAP) is moved into
   ego(t0), the voxel features are sampled at the points and ``score = (cos(f, t_query) + 1) / 2``; AP per query
   over in-grid points and over visible in-grid points (:mod:`langocc.metrics.retrieval`). The teacher-projection
   baseline (the paper's MaskCLIP row) scores the same points with the teacher's 2D features projected onto them;
   chance is the queries' positive rate.

Every figure gets a 95 % bootstrap interval (:mod:`langocc.metrics.intervals`) over the held-out scenes when there
are at least :data:`MIN_SCENES_FOR_SCENE_BOOTSTRAP` of them, else over keyframes (occupancy) and queries
(retrieval); ``eval.json`` says which. What the model used at training and test time is read from its config
(:mod:`langocc.pipeline.run_modalities`).
"""
from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from langocc.config import GridConfig, config_to_dict
from langocc.errors import ConfigError, DataError
from langocc.geometry import transform_points
from langocc.metrics import intervals
from langocc.metrics.occupancy import FREE_CLASS, OccupancyAccumulator, OccupancyScores, confusion_matrix
from langocc.metrics.retrieval import (
    QueryAP,
    RetrievalScores,
    mean_average_precision,
    points_in_grid,
    query_ap,
    retrieval_scores,
    similarity_to_score,
)
from langocc.pipeline.eval_baselines import chance_aps, ground_height_prediction, teacher_lidar_occupancy
from langocc.pipeline.eval_inference import (
    classify_points,
    load_for_inference,
    predict_keyframe,
    query_points,
    save_render_pca,
)
from langocc.pipeline.eval_report import write_json, write_markdown
from langocc.pipeline.eval_scoring import project_teacher_onto_points, prompt_labels, text_similarity, voxel_centres
from langocc.pipeline.eval_text import TextSpace
from langocc.pipeline.run_modalities import Modalities, run_modalities

log = logging.getLogger(__name__)

OCC3D_GRID = GridConfig(bounds=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), shape=(200, 200, 16))
"""The Occ3D-nuScenes label grid (labels are always scored on it, whatever the model's grid)."""

DEFAULT_TAUS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)

MIN_SCENES_FOR_SCENE_BOOTSTRAP = 5
"""Below this many held-out scenes the intervals resample keyframes / queries instead of scenes."""


@dataclass
class EvaluateOptions:
    """What ``langocc evaluate`` reads, and how it scores."""

    checkpoint: Path
    cache_dir: Path
    mcap_dir: Path
    out_dir: Path
    retrieval_dir: Optional[Path] = None
    """POP-3D-format benchmark folder (``DATAROOT/retrieval``); None skips retrieval."""
    split: str = "val"
    """Cache split to evaluate (the scenes' split)."""
    retrieval_split: Optional[str] = None
    """Retrieval CSV to read (``retrieval_anns_{retrieval_split}.csv``); default: ``split`` when it is one of
    all/train/val/test, else ``all`` (only entries of evaluated keyframes are scored either way)."""
    tau: float = 0.1
    """Density threshold: voxels below it are free (the paper: 0.1)."""
    taus: Sequence[float] = DEFAULT_TAUS
    """Thresholds of the sweep picture."""
    device: str = "cpu"
    max_samples: Optional[int] = None
    """Evaluate at most this many keyframes (None = the whole split)."""
    every: int = 1
    """Score every N-th keyframe of each scene (keyframes in the retrieval benchmark are always scored)."""
    occupancy: bool = True
    """Score the Occ3D labels. False: retrieval only, on the keyframes of the benchmark's entries alone (no
    occupancy metrics, tau sweep or BEV pictures; ``every`` no longer matters)."""
    n_bev_pictures: int = 3
    """BEV pictures (prediction vs GT) for the first keyframes."""
    pca_picture: bool = True
    """Rendered-vs-teacher feature PCA picture of the first keyframe."""
    baseline: bool = True
    """Also score the teacher-projection (MaskCLIP-row) baseline: on the retrieval benchmark, and on the Occ3D
    labels (the teacher projected onto each keyframe's LiDAR sweep, voxelised)."""
    use_ema: bool = True
    reducer: Optional[Path] = None
    """The reducer file of a reduced cache (free-text queries are embedded through it)."""
    method_name: Optional[str] = None
    """Row name in the tables (default: LangOcc (Full) / LangOcc (Reduced, L'=...))."""
    input_frames: Optional[int] = None
    """Keyframes the encoder sees (the current one and the previous ``input_frames - 1``): override the
    checkpoint's ``data.num_input_frames`` (None keeps it)."""


@dataclass
class EvaluationResult:
    """Everything ``langocc evaluate`` measured (written as ``EVAL_DIR/eval.json``)."""

    method: str
    occupancy: Optional[OccupancyScores]
    tau: float
    sweep: list[dict]
    retrieval: Optional[RetrievalScores]
    baseline: Optional[RetrievalScores]
    meta: dict
    files: dict[str, str] = field(default_factory=dict)
    ground_height: Optional[OccupancyScores] = None
    """The ground-height geometry baseline on the same voxels (:mod:`langocc.pipeline.eval_baselines`)."""
    teacher_occupancy: Optional[OccupancyScores] = None
    """The teacher projected onto each keyframe's LiDAR sweep, voxelised, on the same voxels
    (:func:`~langocc.pipeline.eval_baselines.teacher_lidar_occupancy`; camera + LiDAR at test time)."""
    gt_geometry: Optional[OccupancyScores] = None
    """Diagnostic: the model's labels at the voxels the ground truth calls occupied (its geometric IoU is 1 by
    construction; its mIoU is what the semantics alone would give)."""
    chance: dict = field(default_factory=dict)
    """Chance retrieval: ``map`` and ``map_visible`` of a random ranking of the same points."""
    intervals: dict = field(default_factory=dict)
    """95 % bootstrap intervals of the figures and of ours minus each baseline (module docstring)."""
    modalities: Optional[Modalities] = None
    per_keyframe: list[dict] = field(default_factory=list)
    """Per scored keyframe: scene, sample token and the confusion matrix at ``tau`` (ours and ground height)."""

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "tau": self.tau,
            "modalities": self.modalities.to_dict() if self.modalities else None,
            "occupancy": self.occupancy.to_dict() if self.occupancy else None,
            "tau_sweep": self.sweep,
            "retrieval": self.retrieval.to_dict() if self.retrieval else None,
            "baseline_teacher_projection": self.baseline.to_dict() if self.baseline else None,
            "baseline_ground_height": self.ground_height.to_dict() if self.ground_height else None,
            "baseline_teacher_projection_occupancy": (self.teacher_occupancy.to_dict() if self.teacher_occupancy
                                                      else None),
            "diagnostic_gt_geometry": self.gt_geometry.to_dict() if self.gt_geometry else None,
            "baseline_chance": self.chance or None,
            "intervals": self.intervals,
            "occupancy_per_keyframe": self.per_keyframe,
            "meta": self.meta,
            "files": self.files,
        }


@dataclass
class _Scores:
    """What the keyframe loop accumulates."""

    taus: list[float]
    tau: float
    acc: dict = field(default_factory=dict)
    ground_acc: OccupancyAccumulator = field(default_factory=OccupancyAccumulator)
    teacher_acc: OccupancyAccumulator = field(default_factory=OccupancyAccumulator)
    gt_geometry_acc: OccupancyAccumulator = field(default_factory=OccupancyAccumulator)
    n_teacher_occ: int = 0
    """Keyframes whose teacher-projection occupancy was scored (all of them, or the row is left out)."""
    per_keyframe: list[dict] = field(default_factory=list)
    per_query: list[QueryAP] = field(default_factory=list)
    per_query_base: list[QueryAP] = field(default_factory=list)
    n_done: int = 0
    n_occ: int = 0

    def __post_init__(self) -> None:
        self.acc = {t: OccupancyAccumulator() for t in self.taus}


@dataclass
class _Context:
    """The loaded model, its text space and the evaluation's fixed inputs."""

    opts: EvaluateOptions
    model: object
    cfg: object
    state: dict
    cache: object
    space: Optional[TextSpace]
    name: str
    prompt_model: Optional[torch.Tensor]
    prompt_label: Optional[np.ndarray]
    prompt_cache: Optional[np.ndarray]
    """The vocabulary's prompts in the cache's (the teacher maps') space, for the teacher baseline."""
    centres: np.ndarray
    ground: np.ndarray
    geometry_only: bool = False
    """An RGB-rendering model (``model.rgb_head``): no language features, so only the geometry is scored (every
    voxel at or above tau counts as occupied; mIoU and retrieval are not defined)."""
    query_cache: dict = field(default_factory=dict)
    baseline_query_cache: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)


def method_name(space: TextSpace, model_dim: int) -> str:
    return f"LangOcc (Reduced, L'={model_dim})" if space.reduced else "LangOcc (Full)"


def _check_options(opts: EvaluateOptions) -> None:
    if opts.every < 1:
        raise ConfigError(f"--every must be >= 1, got {opts.every}")
    if not opts.occupancy and opts.retrieval_dir is None:
        raise ConfigError("nothing to evaluate: occupancy is off (--no-occupancy) and no retrieval benchmark "
                          "(--retrieval) was given")
    if opts.input_frames is not None and opts.input_frames < 1:
        raise ConfigError(f"input frames must be >= 1 (1 = the current keyframe only), got {opts.input_frames}")


def _load_context(opts: EvaluateOptions) -> _Context:
    from langocc.pipeline.feature_cache import FeatureCache

    model, cfg, state = load_for_inference(opts.checkpoint, opts.device, opts.use_ema)
    if opts.input_frames is not None:
        cfg.data.num_input_frames = int(opts.input_frames)
    model_dim = int(model.feature_dim)
    cache = FeatureCache(opts.cache_dir)
    common = dict(opts=opts, model=model, cfg=cfg, state=state, cache=cache,
                  centres=voxel_centres(OCC3D_GRID).reshape(-1, 3), ground=ground_height_prediction(OCC3D_GRID).ravel())
    if cfg.model.rgb_head:
        log.info("%s renders colours (model.rgb_head): geometry only, no mIoU or retrieval", opts.checkpoint)
        return _Context(**common, space=None, name=opts.method_name or "RGB rendering (geometry only)",
                        prompt_model=None, prompt_label=None, prompt_cache=None, geometry_only=True)
    space = TextSpace(cache, state, model_dim, opts.reducer)
    vocab = cache.text_embeddings()
    plabel = np.asarray(vocab.occ3d_indices) if vocab.occ3d_indices else prompt_labels(vocab.class_names)
    prompt_model = torch.from_numpy(space.to_model(vocab.embeddings)).to(opts.device)
    return _Context(**common, space=space, name=opts.method_name or method_name(space, model_dim),
                    prompt_model=prompt_model, prompt_label=plabel,
                    prompt_cache=np.asarray(vocab.embeddings, dtype=np.float32))


def _retrieval_entries(opts: EvaluateOptions) -> dict:
    """sample / lidar token -> its POP-3D entries."""
    entries_by_token = defaultdict(list)
    if opts.retrieval_dir is not None:
        from langocc.pipeline.pop3d import SPLITS, read_benchmark

        rsplit = opts.retrieval_split or (opts.split if opts.split in SPLITS else "all")
        for e in read_benchmark(Path(opts.retrieval_dir), rsplit):
            entries_by_token[e.token].append(e)
    return entries_by_token


def _mcap_index(mcap_dir: Path) -> dict[str, str]:
    """scene name -> MCAP path, for every scene listed by the MCAP manifest."""
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    out = {}
    for path in list_scenes(str(mcap_dir)):
        with open_scene(path) as scene:
            out[scene.info.scene_name] = path
    return out


@dataclass
class _Sweep:
    """One keyframe's LiDAR sweep in ego(t0) and the teacher's features projected onto it."""

    points: np.ndarray
    features: np.ndarray
    seen: np.ndarray


def _teacher_sweep(gkf, ckf) -> _Sweep:
    pts_ego = transform_points(gkf.lidar.T_ego_lidar, np.asarray(gkf.lidar.points)[:, :3])
    features, seen = project_teacher_onto_points(pts_ego, ckf.T_world_ego_lidar, ckf.cameras)
    return _Sweep(pts_ego, features, seen)


def _score_occupancy(ctx: _Context, sc: _Scores, outputs, gkf, scene_name: str,
                     sweep: Optional[_Sweep] = None) -> None:
    """Occ3D confusion on one keyframe's mask_camera: ours (every tau), the ground-height baseline, ours at the
    ground-truth geometry and, given the keyframe's ``sweep``, the teacher projected onto it."""
    gt = np.asarray(gkf.occ.semantics)
    if gt.shape != tuple(OCC3D_GRID.shape):
        raise DataError(f"Occ3D labels of {gkf.sample_token} have shape {gt.shape}, expected {OCC3D_GRID.shape}")
    mask = np.asarray(gkf.occ.mask_camera).astype(bool)
    idx = np.flatnonzero(mask.ravel())  # only voxels inside mask_camera are scored or drawn
    if ctx.geometry_only:
        den = query_points(ctx.model, outputs, ctx.centres[idx], ctx.opts.device)[0].float().cpu().numpy()
        sem = np.zeros(idx.size, np.uint8)  # occupied = class 0: the geometric IoU reads occupied vs free only
    else:
        sem, den = classify_points(ctx.model, outputs, ctx.centres[idx], ctx.prompt_model, ctx.prompt_label,
                                   ctx.opts.device)
    gt_m = gt.ravel()[idx]
    for t in sc.taus:
        sc.acc[t].add(np.where(den < t, FREE_CLASS, sem), gt_m)
    ground_m = ctx.ground[idx]
    sc.ground_acc.add(ground_m, gt_m)
    record = {"scene": scene_name, "sample_token": gkf.sample_token,
              "confusion": confusion_matrix(np.where(den < sc.tau, FREE_CLASS, sem), gt_m).tolist(),
              "ground_height_confusion": confusion_matrix(ground_m, gt_m).tolist()}
    if not ctx.geometry_only:
        at_gt = np.where(gt_m == FREE_CLASS, FREE_CLASS, sem)
        sc.gt_geometry_acc.add(at_gt, gt_m)
        record["gt_geometry_confusion"] = confusion_matrix(at_gt, gt_m).tolist()
        if sweep is not None:
            teacher = teacher_lidar_occupancy(sweep.points, sweep.features, sweep.seen, OCC3D_GRID, ctx.prompt_cache,
                                              ctx.prompt_label).ravel()[idx]
            sc.teacher_acc.add(teacher, gt_m)
            record["teacher_projection_confusion"] = confusion_matrix(teacher, gt_m).tolist()
            sc.n_teacher_occ += 1
    sc.per_keyframe.append(record)
    if sc.n_occ < ctx.opts.n_bev_pictures:
        from langocc.pipeline.viz import save_semantic_bev

        pred = np.full(gt.size, FREE_CLASS, dtype=np.uint8)
        pred[idx] = np.where(den < sc.tau, FREE_CLASS, sem)
        path = Path(ctx.opts.out_dir) / "pictures" / f"bev_{sc.n_occ:02d}_{gkf.sample_token}.png"
        p = save_semantic_bev(pred.reshape(gt.shape), gt, path, mask_camera=mask, bounds=OCC3D_GRID.bounds,
                              title=f"{ctx.name}  {scene_name} #{gkf.index}  tau={sc.tau:g}")
        ctx.files[f"bev_{sc.n_occ:02d}"] = str(p)
    sc.n_occ += 1


def _score_retrieval(ctx: _Context, sc: _Scores, outputs, gkf, entries: list, scene_name: str,
                     sweep: Optional[_Sweep]) -> None:
    """AP of every POP-3D entry of one keyframe, ours and (given the keyframe's ``sweep``) the teacher
    projection, on the same points."""
    if gkf.lidar is None:
        raise DataError(f"keyframe {gkf.sample_token} is in the retrieval benchmark but has no LiDAR in its MCAP")
    pts_ego = (sweep.points if sweep is not None
               else transform_points(gkf.lidar.T_ego_lidar, np.asarray(gkf.lidar.points)[:, :3]))
    n_pts = pts_ego.shape[0]
    in_grid = points_in_grid(pts_ego, ctx.cfg.grid.bounds)
    _, pf = query_points(ctx.model, outputs, pts_ego, ctx.opts.device)
    base_f, seen = (sweep.features, sweep.seen) if sweep is not None else (None, None)
    for e in entries:
        labels, vis = e.labels(n_pts), e.visible_indices(n_pts)
        if e.query not in ctx.query_cache:
            ctx.query_cache[e.query] = ctx.space.model_text([e.query])[0]
        cos = text_similarity(pf, torch.from_numpy(ctx.query_cache[e.query])[None])[:, 0].cpu().numpy()
        sc.per_query.append(query_ap(labels, similarity_to_score(cos), in_grid, vis, e.token, e.query, e.split,
                                     scene_name))
        if sweep is not None:
            if e.query not in ctx.baseline_query_cache:
                ctx.baseline_query_cache[e.query] = ctx.space.cache_text([e.query])[0]
            # same points as ours (in grid, visible); the rare visible point that no cached camera image covers
            # (resized borders) gets the lowest score
            bscore = np.where(seen, similarity_to_score(base_f @ ctx.baseline_query_cache[e.query]), 0.0)
            q = query_ap(labels, bscore, in_grid, vis, e.token, e.query, e.split, scene_name)
            q.ap = float("nan")  # the teacher cannot score points no camera sees (paper: '-')
            sc.per_query_base.append(q)


def _score_scene(ctx: _Context, sc: _Scores, entry, mcap_path: str, entries_by_token: dict, bar) -> None:
    from langocc.pipeline.formats.model_input import input_keyframes
    from langocc.pipeline.mcap_reader import open_scene

    opts = ctx.opts
    cscene = ctx.cache.load_scene(entry)
    by_token = {kf.sample_token: i for i, kf in enumerate(cscene.keyframes)}
    with open_scene(mcap_path) as mscene:
        for gkf in mscene.keyframes():
            i_kf = by_token.get(gkf.sample_token)
            if i_kf is None:
                continue
            if opts.max_samples is not None and sc.n_done >= opts.max_samples:
                break
            ckf, *previous = input_keyframes(cscene.keyframes, i_kf, ctx.cfg.data.num_input_frames)
            entries = [] if ctx.geometry_only else entries_by_token.get(gkf.sample_token, []) + (
                entries_by_token.get(gkf.lidar.sample_data_token, []) if gkf.lidar is not None else [])
            if not entries and (not opts.occupancy or (opts.every > 1 and gkf.index % opts.every != 0)):
                bar.update(1)
                continue
            outputs = predict_keyframe(ctx.model, ctx.cfg, ckf, opts.device, previous)
            score_occ = opts.occupancy and gkf.occ is not None
            sweep = (_teacher_sweep(gkf, ckf) if opts.baseline and not ctx.geometry_only and gkf.lidar is not None
                     and (entries or score_occ) else None)
            if score_occ:
                _score_occupancy(ctx, sc, outputs, gkf, entry.scene_name, sweep)
            if opts.pca_picture and sc.n_done == 0 and not ctx.cfg.model.rgb_head:
                path = Path(opts.out_dir) / "pictures" / f"feature_pca_{gkf.sample_token}.png"
                ctx.files["feature_pca"] = str(save_render_pca(outputs, ctx.cfg, ckf, path, opts.device, ctx.name))
            if entries:
                _score_retrieval(ctx, sc, outputs, gkf, entries, entry.scene_name, sweep)
            sc.n_done += 1
            bar.update(1)


def evaluate(opts: EvaluateOptions, progress: bool = False) -> EvaluationResult:
    """Run the whole evaluation and write ``eval.json``, ``results.md`` and the pictures under ``opts.out_dir``."""
    _check_options(opts)
    t_start = time.time()
    ctx = _load_context(opts)
    entries_by_token = _retrieval_entries(opts)
    scenes = [s for s in ctx.cache.scenes() if s.split == opts.split]
    if not scenes:
        raise DataError(f"{opts.cache_dir}: no scene of split {opts.split!r} in the cache "
                        f"(splits: {sorted({s.split for s in ctx.cache.scenes()})})")
    mcaps = _mcap_index(Path(opts.mcap_dir))
    sc = _Scores(taus=sorted(set(float(t) for t in opts.taus) | {float(opts.tau)}), tau=float(opts.tau))
    bar = _progress(sum(s.n_keyframes for s in scenes), progress, "evaluate")
    for entry in scenes:
        if opts.max_samples is not None and sc.n_done >= opts.max_samples:
            break
        if entry.scene_name not in mcaps:
            raise DataError(f"scene {entry.scene_name} of the cache is not in the MCAP folder {opts.mcap_dir}")
        _score_scene(ctx, sc, entry, mcaps[entry.scene_name], entries_by_token, bar)
    bar.close()
    if sc.n_done == 0:
        raise DataError(f"no keyframe of split {opts.split!r} of the cache was found in the MCAPs of {opts.mcap_dir}")
    if sc.n_occ == 0 and opts.occupancy:
        log.warning("no keyframe has Occ3D labels (ingest with --occ3d): occupancy metrics skipped")
    n_entries = sum(len(v) for v in entries_by_token.values())
    if (opts.retrieval_dir is not None and len(sc.per_query) < n_entries and opts.max_samples is None
            and not ctx.geometry_only):
        log.warning("%d of %d retrieval entries matched no evaluated keyframe", n_entries - len(sc.per_query),
                    n_entries)
    result = _summarise(ctx, sc, time.time() - t_start)
    _write(result, ctx, sc)
    return result


def _summarise(ctx: _Context, sc: _Scores, seconds: float) -> EvaluationResult:
    opts, cfg = ctx.opts, ctx.cfg
    occupancy = sc.acc[sc.tau].scores() if sc.n_occ else None
    sweep = [{"tau": t, "geometric_iou": _f(sc.acc[t].scores().geometric_iou), "miou": _f(sc.acc[t].scores().miou)}
             for t in sc.taus] if sc.n_occ else []
    if ctx.geometry_only and occupancy is not None:  # no classes: only the geometry is a figure
        occupancy.miou = float("nan")
        occupancy.per_class_iou = {k: float("nan") for k in occupancy.per_class_iou}
        sweep = [{**s, "miou": None} for s in sweep]
    retrieval = retrieval_scores(sc.per_query) if sc.per_query else None
    baseline = retrieval_scores(sc.per_query_base) if sc.per_query_base else None
    if baseline is not None:
        baseline.map = float("nan")
    chance = {"map": _f(mean_average_precision(chance_aps(sc.per_query, visible=False))),
              "map_visible": _f(mean_average_precision(chance_aps(sc.per_query, visible=True)))} if sc.per_query else {}
    meta = {
        "checkpoint": str(opts.checkpoint),
        "checkpoint_step": int(ctx.state.get("step", -1)),
        "cache": str(opts.cache_dir),
        "teacher_id": ctx.cache.meta.teacher_id,
        "cache_feature_dim": ctx.cache.meta.feature_dim,
        "model_feature_dim": int(ctx.model.feature_dim),
        "reduced": None if ctx.space is None else ctx.space.reduced,
        "geometry_only": ctx.geometry_only,
        "split": opts.split,
        "n_keyframes": sc.n_done,
        "n_scenes": len({k["scene"] for k in sc.per_keyframe} | {q.scene for q in sc.per_query}),
        "every": opts.every if opts.occupancy else None,
        "occupancy_scored": bool(opts.occupancy),
        "n_keyframes_with_occ3d": sc.n_occ,
        "n_retrieval_queries": len(sc.per_query),
        "model_grid": {"bounds": list(cfg.grid.bounds), "shape": list(cfg.grid.shape)},
        "config_name": cfg.name,
        "input_frames": int(cfg.data.num_input_frames),
        "seconds": round(seconds, 1),
    }
    iv = figure_intervals(sc.per_keyframe, sc.per_query, sc.per_query_base)
    if ctx.geometry_only and "occupancy" in iv:
        iv["occupancy"] = {k: v for k, v in iv["occupancy"].items() if not k.startswith("miou")}
    teacher_all = sc.n_occ and sc.n_teacher_occ == sc.n_occ  # a keyframe without LiDAR leaves the row out
    return EvaluationResult(ctx.name, occupancy, sc.tau, sweep, retrieval, baseline, meta, ctx.files,
                            ground_height=sc.ground_acc.scores() if sc.n_occ else None,
                            teacher_occupancy=sc.teacher_acc.scores() if teacher_all else None,
                            gt_geometry=(sc.gt_geometry_acc.scores() if sc.n_occ and not ctx.geometry_only
                                         else None),
                            chance=chance,
                            intervals=iv,
                            modalities=run_modalities(config_to_dict(cfg)), per_keyframe=sc.per_keyframe)


def _units(scenes: list[str], fallback: str) -> tuple[str, np.ndarray, int]:
    """(unit name, unit index of every item, number of units): scenes when there are enough, else the items."""
    names = sorted(set(scenes))
    if len(names) >= MIN_SCENES_FOR_SCENE_BOOTSTRAP:
        lookup = {n: i for i, n in enumerate(names)}
        return "scene", np.asarray([lookup[s] for s in scenes], dtype=np.int64), len(names)
    return fallback, np.arange(len(scenes), dtype=np.int64), len(scenes)


def _cluster_sums(per_item: np.ndarray, unit_of: np.ndarray, n_units: int) -> np.ndarray:
    """Per-unit sums of per-item confusion matrices."""
    out = np.zeros((n_units,) + per_item.shape[1:], dtype=np.int64)
    np.add.at(out, unit_of, per_item)
    return out


def figure_intervals(per_keyframe: list[dict], per_query: list[QueryAP], per_query_base: list[QueryAP],
                     level: float = 0.95) -> dict:
    """95 % bootstrap intervals of IoU, mIoU, mAP (v) and of ours minus each baseline (module docstring)."""
    out: dict = {"level": level, "resamples": intervals.DEFAULT_RESAMPLES, "method": "percentile bootstrap"}
    if per_keyframe:
        unit, unit_of, n = _units([k["scene"] for k in per_keyframe], "keyframe")
        ours = _cluster_sums(np.asarray([k["confusion"] for k in per_keyframe]), unit_of, n)
        ground = _cluster_sums(np.asarray([k["ground_height_confusion"] for k in per_keyframe]), unit_of, n)
        iou, g_iou = (intervals.confusion_statistic(c, "geometric_iou") for c in (ours, ground))
        miou, g_miou = (intervals.confusion_statistic(c, "miou") for c in (ours, ground))
        out["occupancy"] = {
            "unit": unit, "n_units": n,
            "geometric_iou": intervals.bootstrap(iou, n, level=level),
            "miou": intervals.bootstrap(miou, n, level=level),
            "ground_height_geometric_iou": intervals.bootstrap(g_iou, n, level=level),
            "geometric_iou_minus_ground_height": intervals.paired_difference(iou, g_iou, n, level=level),
            "miou_minus_ground_height": intervals.paired_difference(miou, g_miou, n, level=level),
        }
        for key, name in (("teacher_projection_confusion", "teacher_projection"), ("gt_geometry_confusion",
                                                                                  "gt_geometry")):
            if all(key in k for k in per_keyframe):
                other = _cluster_sums(np.asarray([k[key] for k in per_keyframe]), unit_of, n)
                o_iou, o_miou = (intervals.confusion_statistic(other, m) for m in ("geometric_iou", "miou"))
                out["occupancy"][f"{name}_geometric_iou"] = intervals.bootstrap(o_iou, n, level=level)
                out["occupancy"][f"{name}_miou"] = intervals.bootstrap(o_miou, n, level=level)
                out["occupancy"][f"miou_minus_{name}"] = intervals.paired_difference(miou, o_miou, n, level=level)
    if per_query:
        unit, unit_of, n = _units([q.scene for q in per_query], "query")
        ours_v = intervals.pooled_mean_statistic([q.ap_visible for q in per_query], unit_of)
        chance_v = intervals.pooled_mean_statistic(chance_aps(per_query, visible=True), unit_of)
        rows = {"unit": unit, "n_units": n,
                "map_visible": intervals.bootstrap(ours_v, n, level=level),
                "map_visible_minus_chance": intervals.paired_difference(ours_v, chance_v, n, level=level)}
        if per_query_base and len(per_query_base) == len(per_query):
            base_v = intervals.pooled_mean_statistic([q.ap_visible for q in per_query_base], unit_of)
            rows["baseline_map_visible"] = intervals.bootstrap(base_v, n, level=level)
            rows["map_visible_minus_baseline"] = intervals.paired_difference(ours_v, base_v, n, level=level)
        out["retrieval"] = rows
    return out


def _write(result: EvaluationResult, ctx: _Context, sc: _Scores) -> None:
    out_dir = Path(ctx.opts.out_dir)
    if result.sweep:
        from langocc.pipeline.viz import save_tau_sweep

        p = save_tau_sweep([s["tau"] for s in result.sweep], [_nan(s["geometric_iou"]) for s in result.sweep],
                           [_nan(s["miou"]) for s in result.sweep], out_dir / "pictures" / "tau_sweep.png",
                           chosen_tau=sc.tau, title=f"{ctx.name}: free-space threshold sweep ({ctx.opts.split}, "
                                                    "mask_camera)")
        result.files["tau_sweep"] = str(p)
    result.files["json"] = str(out_dir / "eval.json")
    result.files["markdown"] = str(out_dir / "results.md")
    write_json(result.to_dict(), out_dir / "eval.json")
    write_markdown(result, out_dir / "results.md")


def _f(x: float):
    return None if x is None or (isinstance(x, float) and np.isnan(x)) else float(x)


def _nan(x):
    return float("nan") if x is None else float(x)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="kf", disable=None)
