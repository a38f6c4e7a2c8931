"""Do a checkpoint's voxel features depend on the images? Features at the same points from two scenes' cameras.

For ``--pairs`` pairs of keyframes (A, B) of two different scenes of ``--split`` (keyframe index ``--index`` of
scene i and scene i + 1; every scene of a synthetic world has the same rig), the LiDAR points p of A inside the grid
(ego frame of A) are scored twice by the model: with A's six images, ``f_A(p)``, and with B's six images at the same
ego coordinates, ``f_B(p)``. A model that reads the images gives different features where the two scenes differ; one
that predicts a function of the voxel position alone gives ``f_A = f_B``. The same is measured on the teacher, whose
features differ only through content: ``t_A(p)`` and ``t_B(p)`` are A's and B's teacher maps projected at p
(``project_teacher_onto_points``, points seen by a camera in both, mapped into the model's feature space). Printed per
checkpoint, as means over points and pairs::

    model  cos(f_A, f_B)            1 means "the images do not matter"
    teacher cos(t_A, t_B)           what content changes between the two scenes
    content share = (1 - cos(f_A, f_B)) / (1 - cos(t_A, t_B))

plus ``cos(f_A, mean f_A)``, the spread of the model's features over A's points (the teacher's beside it). Example
(docs/training.md, "Session 12")::

    python benchmarks/content_sensitivity.py --cache QS/cache --mcap QS/mcap --checkpoint RUN/checkpoint.pt
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from langocc.geometry import transform_points
from langocc.metrics.retrieval import points_in_grid
from langocc.pipeline.eval_scoring import project_teacher_onto_points
from langocc.pipeline.evaluate import TextSpace, _mcap_index, load_for_inference, predict_keyframe, query_points
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.mcap_reader import open_scene


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)


def keyframe_pairs(cache: FeatureCache, split: str, n_pairs: int, index: int) -> list[tuple]:
    """[(scene name of A, keyframe A, keyframe B)]: keyframe ``index`` of scenes i and i + 1 of ``split``."""
    entries = [e for e in cache.scenes() if e.split == split]
    if len(entries) < 2:
        raise SystemExit(f"content_sensitivity: split {split!r} of the cache has {len(entries)} scene(s), needs 2")
    pairs = []
    for i in range(min(n_pairs, len(entries) - 1)):
        ka, kb = cache.load_scene(entries[i]).keyframes, cache.load_scene(entries[i + 1]).keyframes
        j = min(index, len(ka) - 1, len(kb) - 1)
        pairs.append((entries[i].scene_name, ka[j], kb[j]))
    return pairs


def lidar_points(mcap_dir: Path, scene_name: str, sample_token: str) -> np.ndarray:
    """(N, 3) LiDAR points of one keyframe in its ego frame, read from the scene's MCAP."""
    with open_scene(_mcap_index(mcap_dir)[scene_name]) as scene:
        for kf in scene.keyframes():
            if kf.sample_token == sample_token:
                return transform_points(kf.lidar.T_ego_lidar, np.asarray(kf.lidar.points)[:, :3])
    raise SystemExit(f"content_sensitivity: keyframe {sample_token} not in the MCAP of {scene_name}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--mcap", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, action="append", required=True, help="repeatable")
    ap.add_argument("--split", default="train")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--index", type=int, default=5, help="keyframe index within each scene")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cache = FeatureCache(args.cache)
    pairs = keyframe_pairs(cache, args.split, args.pairs, args.index)
    points = {a.sample_token: lidar_points(args.mcap, name, a.sample_token) for name, a, _ in pairs}
    print(f"{len(pairs)} pairs of {args.split} keyframes (index {args.index} of consecutive scenes)")
    for ck in args.checkpoint:
        model, cfg, state = load_for_inference(ck)
        space = TextSpace(cache, state, int(model.feature_dim))
        m_ab, m_mean, t_ab, t_mean = [], [], [], []
        for _, a, b in pairs:
            pts = points[a.sample_token]
            pts = pts[points_in_grid(pts, cfg.grid.bounds)]
            feats = [F.normalize(query_points(model, predict_keyframe(model, cfg, kf), pts)[1], dim=1).numpy()
                     for kf in (a, b)]
            fa, fb = feats
            m_ab.append(float((fa * fb).sum(1).mean()))
            m_mean.append(float((fa @ _unit(fa.mean(0, keepdims=True)).T).mean()))
            (ta, sa), (tb, sb) = (project_teacher_onto_points(pts, kf.T_world_ego_lidar, kf.cameras) for kf in (a, b))
            seen = sa & sb
            ta, tb = (space.to_model(t[seen]) for t in (ta, tb))
            t_ab.append(float((ta * tb).sum(1).mean()))
            t_mean.append(float((ta @ _unit(ta.mean(0, keepdims=True)).T).mean()))
        cm, ct = float(np.mean(m_ab)), float(np.mean(t_ab))
        print(f"{ck}\n  model cos(f_A, f_B) {cm:.4f}   teacher cos(t_A, t_B) {ct:.4f}   content share "
              f"{(1 - cm) / (1 - ct):.3f}   spread cos(x, mean): model {np.mean(m_mean):.3f}, teacher {np.mean(t_mean):.3f}")


if __name__ == "__main__":
    main()
