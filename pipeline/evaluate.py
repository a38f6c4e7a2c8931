"""``langocc evaluate``: zero-shot semantic occupancy (Occ3D) and open-vocabulary retrieval (POP-3D) of a checkpoint.

For every keyframe of the chosen split of the feature cache:

1. model input = the cache's 6 images, K and T_ego0_cam of that keyframe, exactly as in training
   (:func:`langocc.pipeline.train.batch.model_inputs`); one forward pass gives density and language voxels;
2. **occupancy**: the model is queried (trilinear, :meth:`LangOccNet.query`) at the Occ3D voxel centres; each
   voxel takes the Occ3D class of its most similar vocabulary prompt (background / sky -> 0 'others'), and 17
   'free' where density < tau; the confusion matrix against the MCAP's Occ3D labels (mask_camera) is summed over
   the split for tau and for every tau of the sweep (:mod:`langocc.metrics.occupancy`);
3. **retrieval** (when a POP-3D folder is given and the keyframe is in it): the LiDAR sweep (MCAP) is moved into
   ego(t0) with T_ego_lidar, the voxel features are sampled at the points, and
   ``score = (cos(f, t_query) + 1) / 2``; AP per query over in-grid points and over visible in-grid points
   (:mod:`langocc.metrics.retrieval`). The baseline of the paper's MaskCLIP row scores the same points with the
   teacher's 2D features projected onto them (cache feature maps, needs the cameras to see the point).

Text lives in three spaces that must match the voxel features: the teacher's (``teacher.encode_text``), the
cache's (teacher, reduced when the cache was written with a reducer) and the model's (cache space, reduced
again when the trainer reduced on the fly). Vocabulary prompts come from the cache's text table; free text is
embedded with the cache's teacher and taken through the same reductions (:class:`TextSpace`).
"""
from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from langocc.config import ExperimentConfig, GridConfig
from langocc.errors import ConfigError, DataError
from langocc.geometry import transform_points
from langocc.metrics.occupancy import FREE_CLASS, OccupancyAccumulator, OccupancyScores
from langocc.metrics.retrieval import (
    RetrievalScores,
    points_in_grid,
    query_ap,
    retrieval_scores,
    similarity_to_score,
)
from langocc.pipeline.eval_report import write_json, write_markdown
from langocc.pipeline.eval_scoring import (
    labels_from_scores,
    prompt_score_volume,
    project_teacher_onto_points,
    prompt_labels,
    text_similarity,
    voxel_centres,
)

log = logging.getLogger(__name__)

OCC3D_GRID = GridConfig(bounds=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), shape=(200, 200, 16))
"""The Occ3D-nuScenes label grid (labels are always scored on it, whatever the model's grid)."""

DEFAULT_TAUS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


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
    """Also score the teacher-projection (MaskCLIP-row) baseline on the retrieval benchmark."""
    use_ema: bool = True
    reducer: Optional[Path] = None
    """The reducer file of a reduced cache (free-text queries are embedded through it)."""
    method_name: Optional[str] = None
    """Row name in the tables (default: LangOcc (Full) / LangOcc (Reduced, L'=...))."""
    lifted_readout: Optional[str] = None
    """``voxels`` / ``points``: override the checkpoint's ``model.lifted_readout`` (None keeps it)."""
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

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "tau": self.tau,
            "occupancy": self.occupancy.to_dict() if self.occupancy else None,
            "tau_sweep": self.sweep,
            "retrieval": self.retrieval.to_dict() if self.retrieval else None,
            "baseline_teacher_projection": self.baseline.to_dict() if self.baseline else None,
            "meta": self.meta,
            "files": self.files,
        }


# ---------------------------------------------------------------------------------------------------- text spaces
class TextSpace:
    """Maps text into the cache's and the model's feature spaces.

    ``cache(x)``: teacher-space embeddings (Q, L) -> cache space (reduced with the cache's reducer if any);
    ``model(x)``: cache-space embeddings -> model space (the checkpoint's on-the-fly reducer if any).
    """

    def __init__(self, cache, checkpoint_state: dict, model_dim: int, cache_reducer_path: Optional[Path] = None):
        self.cache = cache
        self._cache_reducer_path = Path(cache_reducer_path) if cache_reducer_path else None
        self.model_dim = int(model_dim)
        self._teacher = None
        self._cache_reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None  # loaded on first free-text query
        self._model_reduce = _checkpoint_reducer(checkpoint_state)
        cache_dim = cache.meta.feature_dim
        if self._model_reduce is None and cache_dim != self.model_dim:
            raise DataError(
                f"model feature dim {self.model_dim} != cache feature dim {cache_dim} and the checkpoint names no "
                f"reducer: evaluate the checkpoint with the cache it was trained on"
            )

    @property
    def reduced(self) -> bool:
        return self._model_reduce is not None or self.cache.meta.reducer_id is not None

    def teacher_text(self, texts: Sequence[str]) -> np.ndarray:
        """(Q, L) teacher-space embeddings of arbitrary texts (the cache's teacher, templates averaged)."""
        if self._teacher is None:
            from langocc.pipeline.text_embed import teacher_for_cache

            self._teacher = teacher_for_cache(self.cache)  # built once: the teacher is slow to load
        return np.asarray(self._teacher.encode_text(list(texts)), dtype=np.float32)

    def to_cache(self, teacher_emb: np.ndarray) -> np.ndarray:
        if self.cache.meta.reducer_id is None:
            return teacher_emb
        if self._cache_reduce is None:
            self._cache_reduce = _cache_reducer(self.cache, self._cache_reducer_path)
        return _normalize(self._cache_reduce(teacher_emb))

    def to_model(self, cache_emb: np.ndarray) -> np.ndarray:
        out = cache_emb if self._model_reduce is None else self._model_reduce(cache_emb)
        out = _normalize(np.asarray(out, dtype=np.float32))
        if out.shape[1] != self.model_dim:
            raise DataError(f"text embeddings have dim {out.shape[1]}, the model predicts {self.model_dim}")
        return out

    def cache_text(self, texts: Sequence[str]) -> np.ndarray:
        return self.to_cache(self.teacher_text(texts))

    def model_text(self, texts: Sequence[str]) -> np.ndarray:
        return self.to_model(self.cache_text(texts))


def _normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _load_reducer_callable(path: Path, expect_id: Optional[str] = None) -> Callable[[np.ndarray], np.ndarray]:
    """``x (N, L) -> normalize(x U) (N, L')`` of a reducer file written by ``langocc fit-reducer``."""
    from langocc.reducer import Reducer

    reducer = Reducer.load(path)
    if expect_id is not None and reducer.reducer_id != expect_id:
        raise DataError(f"{path}: reducer {reducer.reducer_id}, but {expect_id} is needed here")
    return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)


def _checkpoint_reducer(state: dict) -> Optional[Callable[[np.ndarray], np.ndarray]]:
    """The reducer the trainer applied on the fly, or None.

    ``state["reducer"]`` is the reducer's JSON plus its ``U`` (written by the trainer), or ``{"path", ...}``.
    """
    info = state.get("reducer")
    if not info:
        return None
    from langocc.reducer import Reducer

    if isinstance(info, dict) and info.get("U") is not None:
        U = info["U"]
        U = U.detach().cpu().numpy() if hasattr(U, "detach") else np.asarray(U)
        reducer = Reducer(U=U.astype(np.float32), teacher_id=str(info.get("teacher_id", "")),
                          vocabulary_hash=str(info.get("vocabulary_hash", "")))
        if info.get("reducer_id") and reducer.reducer_id != info["reducer_id"]:
            raise DataError(f"checkpoint reducer U does not match its id {info['reducer_id']} (checkpoint modified?)")
        return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)
    path = Path(info["path"]) if isinstance(info, dict) else Path(info)
    rid = info.get("reducer_id") if isinstance(info, dict) else None
    if not path.is_file():
        raise DataError(f"the checkpoint was trained with the reducer {path}, which is missing")
    return _load_reducer_callable(path, rid)


def _cache_reducer(cache, reducer_path: Optional[Path]) -> Callable[[np.ndarray], np.ndarray]:
    """The reducer a reduced cache was written with (needed to embed free text into the cache's space): the copy
    in the cache folder (:func:`langocc.pipeline.text_embed.cache_reducer`), or ``reducer_path``."""
    if reducer_path is not None:
        return _load_reducer_callable(Path(reducer_path), cache.meta.reducer_id)
    from langocc.pipeline.text_embed import cache_reducer

    reducer = cache_reducer(cache)
    return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)


# --------------------------------------------------------------------------------------------- model + ground truth
def load_for_inference(checkpoint: Path, device: str = "cpu", use_ema: bool = True):
    """``(model, config, state)`` from a checkpoint, on ``device``, eval mode."""
    from langocc.pipeline.train.checkpoint import load_model

    model, cfg, state = load_model(Path(checkpoint), map_location="cpu", use_ema=use_ema)
    return model.to(device).eval(), cfg, state


def set_lifted_readout(model, mode: str) -> None:
    """Switch a loaded model's ``model.lifted_readout`` (``voxels`` / ``points``); ValueError where it does not
    apply (:func:`~langocc.model.langocc_net.check_lifted_readout`)."""
    import dataclasses

    from langocc.model.langocc_net import check_lifted_readout

    new_cfg = dataclasses.replace(model.cfg, lifted_readout=mode)
    check_lifted_readout(new_cfg)
    model.cfg.lifted_readout = mode


@torch.no_grad()
def predict_keyframe(model, cfg: ExperimentConfig, keyframe, device: str = "cpu", previous=()):
    """VoxelOutputs of one cached keyframe (model input built exactly as in training). ``previous``: the cached
    keyframes t-1, t-2, ... the encoder also sees (``data.num_input_frames`` - 1 of them,
    :func:`~langocc.pipeline.train.batch.input_keyframes`)."""
    from langocc.pipeline.train.batch import frames_kwargs, model_input_tensors

    images, K, T = model_input_tensors(keyframe, tuple(cfg.model.image_size), previous)
    return model(images.to(device), K.to(device), T.to(device), **frames_kwargs(1 + len(previous)))


@torch.no_grad()
def query_points(model, outputs, points: np.ndarray, device: str = "cpu", chunk: int = 65536):
    """(density (N,), features (N, L)) of the model at points (N, 3) in ego(t0), trilinear."""
    dens, feats = [], []
    pts = torch.from_numpy(np.asarray(points, dtype=np.float32)).to(device)
    for i in range(0, pts.shape[0], chunk):
        d, f = model.query(pts[None, i : i + chunk], outputs)
        dens.append(d[0])
        feats.append(f[0])
    return torch.cat(dens), torch.cat(feats)


@torch.no_grad()
def classify_points(model, outputs, points: np.ndarray, prompt_emb: torch.Tensor, prompt_label: np.ndarray,
                    device: str = "cpu", chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """(Occ3D label of the best prompt (N,) uint8, density (N,) float32) at points (N, 3).

    The model is queried on the prompt-score volume ``S = <V_psi, t_p>`` (:func:`prompt_score_volume`; same
    argmax as scoring the interpolated features, P instead of L channels). The label ignores density; apply tau
    with ``where(d < tau, 17, label)``. With ``model.lifted_readout: points`` the features are read at the points
    (``outputs.point_readout``) and scored there, ``S_p = <psi(x), t_p / |t_p|>``.
    """
    from langocc.model import VoxelOutputs

    at_points = outputs.point_readout is not None
    scores = outputs if at_points else VoxelOutputs(density=outputs.density,
                                                     features=prompt_score_volume(outputs.features, prompt_emb))
    t = F.normalize(prompt_emb.to(device, torch.float32), dim=-1)
    labels, dens = [], []
    for i in range(0, points.shape[0], chunk):
        d, s = query_points(model, scores, points[i : i + chunk], device, chunk)
        if at_points:
            s = s.float() @ t.T
        labels.append(labels_from_scores(s, d, prompt_label, tau=-1.0).cpu().numpy().astype(np.uint8))
        dens.append(d.float().cpu().numpy())
    if not labels:
        return np.zeros(0, np.uint8), np.zeros(0, np.float32)
    return np.concatenate(labels), np.concatenate(dens)


def _mcap_index(mcap_dir: Path) -> dict[str, str]:
    """scene name -> MCAP path, for every scene listed by the MCAP manifest."""
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    out = {}
    for path in list_scenes(str(mcap_dir)):
        with open_scene(path) as scene:
            out[scene.info.scene_name] = path
    return out


# ----------------------------------------------------------------------------------------------------- evaluation
def method_name(space: TextSpace, model_dim: int) -> str:
    return f"LangOcc (Reduced, L'={model_dim})" if space.reduced else "LangOcc (Full)"


def evaluate(opts: EvaluateOptions, progress: bool = False) -> EvaluationResult:
    """Run the whole evaluation and write ``eval.json``, ``results.md`` and the pictures under ``opts.out_dir``."""
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.mcap_reader import open_scene
    from langocc.pipeline.train.batch import input_keyframes

    if opts.every < 1:
        raise ValueError(f"every must be >= 1, got {opts.every}")
    if not opts.occupancy and opts.retrieval_dir is None:
        raise ConfigError("nothing to evaluate: occupancy is off (--no-occupancy) and no retrieval benchmark "
                          "(--retrieval) was given")
    t_start = time.time()
    out_dir = Path(opts.out_dir)
    pic_dir = out_dir / "pictures"
    model, cfg, state = load_for_inference(opts.checkpoint, opts.device, opts.use_ema)
    if opts.lifted_readout is not None:
        try:
            set_lifted_readout(model, opts.lifted_readout)
        except ValueError as exc:
            raise ConfigError(f"{opts.checkpoint}: {exc}") from None
    if opts.input_frames is not None:
        if opts.input_frames < 1:
            raise ConfigError(f"input frames must be >= 1 (1 = the current keyframe only), got {opts.input_frames}")
        cfg.data.num_input_frames = int(opts.input_frames)
    model_dim = int(model.feature_dim)
    cache = FeatureCache(opts.cache_dir)
    space = TextSpace(cache, state, model_dim, opts.reducer)
    name = opts.method_name or method_name(space, model_dim)

    vocab = cache.text_embeddings()
    plabel = np.asarray(vocab.occ3d_indices) if vocab.occ3d_indices else prompt_labels(vocab.class_names)
    prompt_model = torch.from_numpy(space.to_model(vocab.embeddings)).to(opts.device)

    entries_by_token = defaultdict(list)
    if opts.retrieval_dir is not None:
        from langocc.pipeline.pop3d import SPLITS, read_benchmark

        rsplit = opts.retrieval_split or (opts.split if opts.split in SPLITS else "all")
        for e in read_benchmark(Path(opts.retrieval_dir), rsplit):
            entries_by_token[e.token].append(e)
    query_cache: dict[str, np.ndarray] = {}
    baseline_query_cache: dict[str, np.ndarray] = {}

    taus = sorted(set(float(t) for t in opts.taus) | {float(opts.tau)})
    acc = {t: OccupancyAccumulator() for t in taus}
    per_query, per_query_base = [], []
    files: dict[str, str] = {}
    centres = voxel_centres(OCC3D_GRID).reshape(-1, 3)
    mcaps = _mcap_index(Path(opts.mcap_dir))
    n_done, n_occ = 0, 0
    scenes = [s for s in cache.scenes() if s.split == opts.split]
    if not scenes:
        raise DataError(f"{opts.cache_dir}: no scene of split {opts.split!r} in the cache "
                        f"(splits: {sorted({s.split for s in cache.scenes()})})")
    bar = _progress(sum(s.n_keyframes for s in scenes), progress, "evaluate")
    for entry in scenes:
        if opts.max_samples is not None and n_done >= opts.max_samples:
            break
        cscene = cache.load_scene(entry)
        by_token = {kf.sample_token: i for i, kf in enumerate(cscene.keyframes)}
        if entry.scene_name not in mcaps:
            raise DataError(f"scene {entry.scene_name} of the cache is not in the MCAP folder {opts.mcap_dir}")
        with open_scene(mcaps[entry.scene_name]) as mscene:
            for gkf in mscene.keyframes():
                i_kf = by_token.get(gkf.sample_token)
                if i_kf is None:
                    continue
                ckf, *previous = input_keyframes(cscene.keyframes, i_kf, cfg.data.num_input_frames)
                if opts.max_samples is not None and n_done >= opts.max_samples:
                    break
                entries = entries_by_token.get(gkf.sample_token, []) + (
                    entries_by_token.get(gkf.lidar.sample_data_token, []) if gkf.lidar is not None else [])
                if not entries and (not opts.occupancy or (opts.every > 1 and gkf.index % opts.every != 0)):
                    bar.update(1)
                    continue
                outputs = predict_keyframe(model, cfg, ckf, opts.device, previous)
                # ---- occupancy
                if opts.occupancy and gkf.occ is not None:
                    gt = np.asarray(gkf.occ.semantics)
                    if gt.shape != tuple(OCC3D_GRID.shape):
                        raise DataError(f"Occ3D labels of {gkf.sample_token} have shape {gt.shape}, expected {OCC3D_GRID.shape}")
                    mask = np.asarray(gkf.occ.mask_camera).astype(bool)
                    idx = np.flatnonzero(mask.ravel())  # only voxels inside mask_camera are scored or drawn
                    sem_m, den_m = classify_points(model, outputs, centres[idx], prompt_model, plabel, opts.device)
                    gt_m = gt.ravel()[idx]
                    for t in taus:
                        acc[t].add(np.where(den_m < t, FREE_CLASS, sem_m), gt_m)
                    if n_occ < opts.n_bev_pictures:
                        from langocc.pipeline.viz import save_semantic_bev

                        pred = np.full(gt.size, FREE_CLASS, dtype=np.uint8)
                        pred[idx] = np.where(den_m < opts.tau, FREE_CLASS, sem_m)
                        p = save_semantic_bev(pred.reshape(gt.shape), gt, pic_dir / f"bev_{n_occ:02d}_{gkf.sample_token}.png",
                                              mask_camera=mask, bounds=OCC3D_GRID.bounds,
                                              title=f"{name}  {entry.scene_name} #{gkf.index}  tau={opts.tau:g}")
                        files[f"bev_{n_occ:02d}"] = str(p)
                    n_occ += 1
                # ---- pictures of rendered features
                if opts.pca_picture and n_done == 0 and not cfg.model.rgb_head:
                    p = save_render_pca(outputs, cfg, ckf, pic_dir / f"feature_pca_{gkf.sample_token}.png", opts.device, title=name)
                    files["feature_pca"] = str(p)
                # ---- retrieval
                if entries:
                    if gkf.lidar is None:
                        raise DataError(f"keyframe {gkf.sample_token} is in the retrieval benchmark but has no LiDAR in its MCAP")
                    pts_ego = transform_points(gkf.lidar.T_ego_lidar, np.asarray(gkf.lidar.points)[:, :3])
                    n_pts = pts_ego.shape[0]
                    in_grid = points_in_grid(pts_ego, cfg.grid.bounds)
                    _, pf = query_points(model, outputs, pts_ego, opts.device)
                    base_f = seen = None
                    if opts.baseline:
                        base_f, seen = project_teacher_onto_points(pts_ego, ckf.T_world_ego_lidar, ckf.cameras)
                    for e in entries:
                        labels = e.labels(n_pts)
                        vis = e.visible_indices(n_pts)
                        if e.query not in query_cache:
                            query_cache[e.query] = space.model_text([e.query])[0]
                        cos = text_similarity(pf, torch.from_numpy(query_cache[e.query])[None])[:, 0].cpu().numpy()
                        per_query.append(query_ap(labels, similarity_to_score(cos), in_grid, vis, e.token, e.query,
                                                  e.split, entry.scene_name))
                        if opts.baseline:
                            if e.query not in baseline_query_cache:
                                baseline_query_cache[e.query] = space.cache_text([e.query])[0]
                            bcos = base_f @ baseline_query_cache[e.query]
                            # same points as ours (in grid, visible); the rare visible point that no cached camera
                            # image covers (resized borders) gets the lowest score
                            bscore = np.where(seen, similarity_to_score(bcos), 0.0)
                            q = query_ap(labels, bscore, in_grid, vis, e.token, e.query, e.split, entry.scene_name)
                            q.ap = float("nan")  # the teacher cannot score points no camera sees (paper: '-')
                            per_query_base.append(q)
                n_done += 1
                bar.update(1)
    bar.close()
    if n_done == 0:
        raise DataError(f"no keyframe of split {opts.split!r} of the cache was found in the MCAPs of {opts.mcap_dir}")
    if n_occ == 0 and opts.occupancy:
        log.warning("no keyframe has Occ3D labels (ingest with --occ3d): occupancy metrics skipped")
    n_entries = sum(len(v) for v in entries_by_token.values())
    if opts.retrieval_dir is not None and len(per_query) < n_entries and opts.max_samples is None:
        log.warning("%d of %d retrieval entries matched no evaluated keyframe", n_entries - len(per_query), n_entries)

    occupancy = acc[float(opts.tau)].scores() if n_occ else None
    sweep = [
        {"tau": t, "geometric_iou": _f(acc[t].scores().geometric_iou), "miou": _f(acc[t].scores().miou)} for t in taus
    ] if n_occ else []
    retrieval = retrieval_scores(per_query) if per_query else None
    baseline = retrieval_scores(per_query_base) if per_query_base else None
    if baseline is not None:
        baseline.map = float("nan")
    meta = {
        "checkpoint": str(opts.checkpoint),
        "checkpoint_step": int(state.get("step", -1)),
        "cache": str(opts.cache_dir),
        "teacher_id": cache.meta.teacher_id,
        "cache_feature_dim": cache.meta.feature_dim,
        "model_feature_dim": model_dim,
        "reduced": space.reduced,
        "split": opts.split,
        "n_keyframes": n_done,
        "every": opts.every if opts.occupancy else None,
        "occupancy_scored": bool(opts.occupancy),
        "n_keyframes_with_occ3d": n_occ,
        "n_retrieval_queries": len(per_query),
        "model_grid": {"bounds": list(cfg.grid.bounds), "shape": list(cfg.grid.shape)},
        "config_name": cfg.name,
        "lifted_readout": model.cfg.lifted_readout if model.cfg.lifted_image_head else None,
        "input_frames": int(cfg.data.num_input_frames),
        "seconds": round(time.time() - t_start, 1),
    }
    result = EvaluationResult(name, occupancy, float(opts.tau), sweep, retrieval, baseline, meta, files)
    if sweep:
        from langocc.pipeline.viz import save_tau_sweep

        p = save_tau_sweep([s["tau"] for s in sweep], [_nan(s["geometric_iou"]) for s in sweep],
                           [_nan(s["miou"]) for s in sweep], pic_dir / "tau_sweep.png", chosen_tau=opts.tau,
                           title=f"{name}: free-space threshold sweep ({opts.split}, mask_camera)")
        files["tau_sweep"] = str(p)
    files["json"] = str(out_dir / "eval.json")
    files["markdown"] = str(out_dir / "results.md")
    write_json(result.to_dict(), out_dir / "eval.json")
    write_markdown(result, out_dir / "results.md")
    return result


@torch.no_grad()
def save_render_pca(outputs, cfg: ExperimentConfig, keyframe, path: Path, device: str = "cpu", title: str = "") -> Path:
    """Render the voxel features into each camera at the teacher map's cell centres; PNG of the PCA of both."""
    from langocc.rendering import camera_to_reference, rays_from_pixels, render_with_config
    from langocc.pipeline.viz import save_feature_pca

    images, teacher, rendered, names = [], [], [], []
    for cam in keyframe.cameras:
        fmap = cam.feature_map()
        h, w = fmap.shape[:2]
        H, W = cam.image.shape[:2]
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        uv = np.stack([(jj + 0.5) * W / w - 0.5, (ii + 0.5) * H / h - 0.5], axis=-1).reshape(-1, 2)
        T_ref_cam = camera_to_reference(keyframe.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
        o, d, _ = rays_from_pixels(torch.from_numpy(uv.astype(np.float32)).to(device), torch.from_numpy(np.asarray(cam.K, dtype=np.float32)).to(device),
                                   torch.from_numpy(T_ref_cam.astype(np.float32)).to(device))
        res = render_with_config(outputs.density[0], outputs.features[0], o, d, cfg.grid, cfg.render, training=False)
        rendered.append(res.features.float().cpu().numpy().reshape(h, w, -1))
        teacher.append(fmap)
        images.append(cam.image)
        names.append(cam.name)
    return save_feature_pca(images, teacher, rendered, names, path, title=title)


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

    return tqdm(total=total, desc=desc, unit="kf")
