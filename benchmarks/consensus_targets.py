"""Consensus teacher maps of a cached scene: the targets of ``image_distill.py --consensus-horizon H``.

A keyframe's teacher maps with every cell that a LiDAR return projects to replaced by the multi-view consensus there
(:mod:`langocc.consensus`): the mean teacher feature of the return's voxel (``voxel`` metres, in the scene's ego(t0)
frame, so the world is taken as static) over every camera of keyframes t-H..t+H that saw a return in it. The cells
no return reaches (sky, beyond the LiDAR's field of view) keep the keyframe's own teacher. Everything is read from
the feature cache: ``ray_uv`` / ``ray_depth`` give each camera's returns
(:func:`~langocc.pipeline.train.batch.window_lidar`), the stored maps the features.

A diagnostic (docs/training.md, "Session 28"): a 2D head trained against these maps scores as one trained against
the teacher's own, so no training option uses them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from langocc.consensus import cell_index, cell_means, voxel_ids, window_consensus
from langocc.pipeline.train.batch import teacher_maps, window_lidar


@dataclass(frozen=True)
class ConsensusStats:
    """How much of a scene's maps the consensus replaced: ``cells`` replaced of ``total`` cells, and the mean cosine
    between the replaced cells' consensus and their own teacher feature (1 = the views agree with this one)."""

    cells: int
    total: int
    mean_cos: float

    @property
    def coverage(self) -> float:
        return self.cells / max(self.total, 1)


def scene_consensus_maps(keyframes: Sequence, horizon: int, voxel: float,
                         reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None
                         ) -> tuple[list[np.ndarray], ConsensusStats]:
    """Per keyframe of one scene (``keyframes`` time-ordered, as cached): (N, h, w, L) float16 teacher maps
    (:func:`~langocc.pipeline.train.batch.teacher_maps`, through ``reduce``) with the cells that LiDAR returns project to replaced by
    the consensus of keyframes t-``horizon``..t+``horizon`` (``voxel`` m voxels); and the scene's
    :class:`ConsensusStats`. Features are pooled in the maps' space (after ``reduce``)."""
    if not keyframes:
        return [], ConsensusStats(0, 0, float("nan"))
    lidar = window_lidar(keyframes, keyframes[0])  # every return in ego(t0) of the scene
    points, feats, rows = [], [], []  # per keyframe: (M_k, 3), (M_k, L), [(camera, first, last, kept uv)]
    for kf, cams in zip(keyframes, lidar):
        p_k, f_k, r_k, n = [], [], [], 0
        for c, (cam, lid) in enumerate(zip(kf.cameras, cams)):
            if lid is None:
                continue
            keep = np.isfinite(lid.distance)
            if not keep.any():
                continue
            uv = np.asarray(cam.ray_uv, dtype=np.float64)[keep]
            f = cam.features_at(uv)
            if reduce is not None:
                f = np.asarray(reduce(f.astype(np.float32)), dtype=np.float32)
            p_k.append(lid.points[keep])
            f_k.append(f)
            r_k.append((c, n, n + len(uv), uv))
            n += len(uv)
        points.append(np.concatenate(p_k) if p_k else np.zeros((0, 3)))
        feats.append(np.concatenate(f_k) if f_k else None)
        rows.append(r_k)
    L = next((f.shape[1] for f in feats if f is not None), 0)
    feats = [np.zeros((0, L), np.float32) if f is None else f for f in feats]  # keyframes without a return
    ids, n_voxels = voxel_ids(np.concatenate(points), voxel)
    splits = np.cumsum([len(p) for p in points])[:-1]
    consensus = window_consensus(np.split(ids, splits), feats, n_voxels, horizon)
    out, replaced, total, cos_sum = [], 0, 0, 0.0
    for kf, g, r_k in zip(keyframes, consensus, rows):
        maps = teacher_maps(kf, reduce).astype(np.float32)
        n, h, w, Lm = maps.shape
        total += n * h * w
        for c, a, b, uv in r_k:
            cam = kf.cameras[c]
            means, counts = cell_means(g[a:b], cell_index(uv, cam.image_size, (h, w)), h * w)
            flat = maps[c].reshape(h * w, Lm)
            hit = counts > 0
            own = flat[hit] / np.maximum(np.linalg.norm(flat[hit], axis=1, keepdims=True), 1e-12)
            cos_sum += float((own * means[hit]).sum())
            flat[hit] = means[hit]
            replaced += int(hit.sum())
        out.append(maps.astype(np.float16))
    return out, ConsensusStats(replaced, total, cos_sum / replaced if replaced else float("nan"))


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def main() -> None:
    """How close the consensus maps of a noisy teacher's cache come to a cleaner teacher of the same keyframes:
    the mean cosine, over the replaced cells, of the noisy teacher's own cells and of their consensus to the clean
    teacher's cells (both caches of one MCAP folder, full feature space)."""
    import argparse

    from tqdm import tqdm

    from langocc.pipeline.feature_cache import FeatureCache

    ap = argparse.ArgumentParser(description=main.__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True, help="the noisy teacher's feature cache")
    ap.add_argument("--clean", required=True, help="a cleaner teacher's cache of the same keyframes")
    ap.add_argument("--horizon", type=int, nargs="+", default=[0, 2, 12])
    ap.add_argument("--voxel", type=float, default=0.5)
    ap.add_argument("--split", default="train")
    ap.add_argument("--scenes", type=int, default=2, help="the first N scenes of the split")
    args = ap.parse_args()
    noisy, clean = FeatureCache(args.cache), FeatureCache(args.clean)
    entries = [e for e in noisy.scenes() if e.split == args.split][:args.scenes]
    print("| H | cells replaced | consensus vs own cell | own cell vs clean | consensus vs clean |")
    print("|---|---|---|---|---|")
    for h in args.horizon:
        raw, cons, own, cells, total = [], [], [], 0, 0
        for entry in tqdm(entries, desc=f"H = {h}", unit="scene", leave=False):
            kfs = noisy.load_scene(entry).keyframes
            by_token = {k.sample_token: k for k in clean.load_scene(entry.scene_name).keyframes}
            maps, stats = scene_consensus_maps(kfs, h, args.voxel)
            cells, total = cells + stats.cells, total + stats.total
            own.append(stats.mean_cos * stats.cells if stats.cells else 0.0)
            for kf, m in zip(kfs, maps):
                t = _unit(teacher_maps(by_token[kf.sample_token]).astype(np.float32))
                r, c = _unit(teacher_maps(kf).astype(np.float32)), _unit(m.astype(np.float32))
                hit = np.abs(c - r).sum(-1) > 1e-3
                raw.append((r * t).sum(-1)[hit])
                cons.append((c * t).sum(-1)[hit])
        print(f"| {h} | {cells / max(total, 1):.1%} | {sum(own) / max(cells, 1):.3f} | "
              f"{np.concatenate(raw).mean():.3f} | {np.concatenate(cons).mean():.3f} |")


if __name__ == "__main__":
    main()
