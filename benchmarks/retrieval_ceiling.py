"""Where retrieval is lost: the teacher's own features put into a voxel grid, and a checkpoint's 2D and 3D features.

For every keyframe of the retrieval benchmark (its split), the teacher's 2D features are projected onto that
keyframe's LiDAR points (the baseline of the paper's MaskCLIP row, ``project_teacher_onto_points``), averaged per
voxel of a grid (``V[v] = normalize(mean_{p in v} f(p))``, empty voxels 0) and read back at the same points the way
``langocc evaluate`` reads a model (trilinear, ``sample_volume``), or voxel-constant (nearest). The mAP (v) of these
scores is what a model could reach at best on that grid if it placed the teacher's features exactly at the surfaces
LiDAR sees (the points to score are the very points that built the grid, so it is an upper bound for the grid,
not a method). Printed beside the teacher projection of the same run.

``--horizon H`` (repeatable) adds the same grid built from the teacher of keyframes ``t - H .. t + H`` (clamped to
the scene): each keyframe's own LiDAR points, projected onto its own cameras, brought into ego(t) by the ego poses
(``p_t = inv(T_world_ego(t)) T_world_ego(k) p_k``) and averaged per voxel together. That is what the rendering loss
of horizon H could average at best: every view of a surface over the window, with the true (LiDAR) geometry.
Moving objects smear along their path, as they do in the rendering loss.

``--checkpoint RUN/checkpoint.pt`` (a model with ``model.image_head``) adds two rows on the same points: the
model's own 2D head projected onto the LiDAR points exactly as the teacher is (what the image encoder has learnt,
before any lifting), and the model's voxel features sampled at the points (what ``langocc evaluate`` scores). A
``model.lifted_image_head`` model (``voxel_sampling``) adds its features read at the points
(``model.lifted_readout=points``) and that read's two terms alone, ``psi(x) = h(x) + W_img c(x) + b_img``: the
lifted 2D head (``W_img c(x) + b_img``, its prediction at the point's pixels, averaged over the cameras before it
is normalised) and the 3D head's residual ``h(x)`` (trilinear): which of the two loses what the 2D head knew. A
checkpoint trained in a reduced space (``--reducer``) adds the teacher projection passed through that reducer and
scored against the reduced queries: what the subspace itself leaves of retrieval::

    python benchmarks/retrieval_ceiling.py --cache QS/cache --mcap QS/mcap --retrieval QS/dataroot/retrieval \
        --split val --grid cpu --grid paper [--horizon 12] [--checkpoint RUN/checkpoint.pt] [--pool 2] [--json ROWS.json]

``--pool N`` (repeatable) adds the teacher projection from its maps area-pooled by N x N cells: how much of the
teacher a coarser map (a 2D head's, at its own stride) could keep.

``--reducer R.pt`` (repeatable; ``langocc fit-reducer`` files of the cache's teacher) adds the teacher projection
passed through each reducer, scored against the reduced queries, without a checkpoint: what a linear L'-channel
bottleneck leaves of the teacher. A 2D head that maps C context channels linearly into the teacher space (``model.
image_head`` on ``model.lift_channels = C``) is such a bottleneck, and the row of an L' = C reducer is a proxy for
it, not its bound: the reducer is fitted to the vocabulary's text embeddings, not to image features, so a learned
head can pass it (docs/training.md, session 20: 47.7 mAP (v) at 16 channels against the L' = 16 row's 46.1).

``--look-alikes`` (synthetic worlds: LiDAR instance ids and an instance table with colours, ``synthetic_instances.v2``)
adds two rows that need no teacher: a perfect camera-only recogniser of what the world renders. The world draws a
description's template independently of the object's shape and materials, so the positives of "a red hatchback" look
exactly like the red cars described otherwise ("a red coupe"). Both rows rank every instance of a positive's kind
and rendered colour above all other points. "tied" gives all of them one score (the AP of a query is then its
positives' share of the tied points: what a teacher that gives look-alikes one feature scores, up to its noise);
"random order" ranks those instances in a random order (one score per instance) and averages the AP over 64 orders:
the expected AP of a model that recognises kind and colour perfectly and tells look-alikes apart only by chance.

``--input-frames F`` (with a ``lifted_image_head`` checkpoint) adds the rows of ``benchmarks/temporal_readout.py``:
the model fed keyframes t .. t-F+1, the previous keyframes in its lifted term only, and their views weighted by the
transmittance of the model's own density (what occlusion between the ego positions costs), and by that and their
agreement with keyframe t's views (what moving objects cost).

``--json`` writes every row's scores with the per-query APs (the ``retrieval`` layout of ``langocc evaluate``'s
``eval.json``), to see which queries a row loses.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from langocc.config import load_config
from langocc.errors import ConfigError, DataError
from langocc.geometry import invert_transform, transform_points
from langocc.metrics.retrieval import points_in_grid, query_ap, retrieval_scores, similarity_to_score
from langocc.model import VoxelOutputs
from langocc.model.lifting import frustum_voxel_index
from langocc.model.voxel_sampling import sample_camera_features
from langocc.pipeline.eval_scoring import project_teacher_onto_points, sample_volume
from langocc.pipeline.evaluate import (TextSpace, _mcap_index, load_for_inference, predict_keyframe, query_points,
                                      set_lifted_readout)
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.mcap_reader import open_scene
from langocc.pipeline.pop3d import read_benchmark
from langocc.pipeline.train.batch import input_keyframes
from langocc.reducer import Reducer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from temporal_readout import temporal_rows  # noqa: E402


def splat_sum(points: np.ndarray, feats: np.ndarray, keep: np.ndarray, grid) -> torch.Tensor:
    """(X * Y * Z, L) sums of ``feats`` of the kept points per voxel (flat index of ``frustum_voxel_index``)."""
    flat, inside = frustum_voxel_index(torch.from_numpy(points), grid)
    ok = torch.from_numpy(keep) & inside
    vol = torch.zeros(int(np.prod(grid.shape)), feats.shape[1])
    vol.index_add_(0, flat[ok], torch.from_numpy(np.asarray(feats, dtype=np.float32)[ok.numpy()]))
    return vol


def as_volume(sums: torch.Tensor, grid) -> torch.Tensor:
    """[L, X, Y, Z] normalised voxel means from :func:`splat_sum`'s sums (0 where no point fell)."""
    return F.normalize(sums, dim=1).view(*grid.shape, -1).permute(3, 0, 1, 2).contiguous()


def splat(points: np.ndarray, feats: np.ndarray, keep: np.ndarray, grid) -> torch.Tensor:
    """[L, X, Y, Z] volume: normalised mean of ``feats`` of the kept points per voxel (0 where none)."""
    return as_volume(splat_sum(points, feats, keep, grid), grid)


def nearest(volume: torch.Tensor, points: np.ndarray, grid) -> torch.Tensor:
    """Voxel-constant lookup (N, L) of ``volume`` [L, X, Y, Z] at points (points outside the grid read voxel 0; the
    scores leave them out)."""
    flat, _ = frustum_voxel_index(torch.from_numpy(points), grid)
    return volume.reshape(volume.shape[0], -1)[:, flat].T


LIFTED_ROWS = ("checkpoint: its features read at the points (lifted_readout=points)",
               "checkpoint: its lifted 2D head alone, at the points",
               "checkpoint: its 3D residual alone, at the points")
VOXEL_ROWS = ("checkpoint: voxel features (langocc evaluate)",) + LIFTED_ROWS
REDUCED_TEACHER_ROW = "teacher projection in the checkpoint's reduced space"


class MapCamera:
    """A cached camera whose ``features_at`` samples another feature map [L, h, w] covering its image (bilinear,
    the lifting's pixel convention, :func:`~langocc.model.voxel_sampling.sample_camera_features`)."""

    def __init__(self, cam, fmap: torch.Tensor):
        self.image, self.K, self.T_world_ego, self.T_ego_cam = cam.image, cam.K, cam.T_world_ego, cam.T_ego_cam
        self.fmap = fmap.float()

    def features_at(self, uv: np.ndarray) -> np.ndarray:
        uv_t = torch.from_numpy(np.asarray(uv, dtype=np.float32))[None, None]  # (1, 1, P, 2)
        s = sample_camera_features(self.fmap[None, None], uv_t, torch.ones(uv_t.shape[:3], dtype=torch.bool),
                                   self.image.shape[:2])[0, :-1]  # (L, P); the last channel is the camera count
        return F.normalize(s.T, dim=1).numpy()


def model_rows(model, cfg, ckf, pts: np.ndarray, previous=()) -> dict[str, torch.Tensor]:
    """The model's 2D head projected onto the points, and its voxel features at the points (trilinear); for a lifted
    model also :func:`lifted_rows`. ``previous``: the keyframes before ``ckf`` that the encoder also sees (the
    checkpoint's ``data.num_input_frames``, as in ``langocc evaluate``). One forward per keyframe: a lifted model
    runs with the points readout, whose voxel volume is the voxels readout's (the volume does not depend on the
    readout)."""
    lifted = model.cfg.lifted_image_head and model.cfg.encoder == "voxel_sampling"
    own = model.cfg.lifted_readout
    if lifted and own != "points":
        set_lifted_readout(model, "points")
        try:
            out = predict_keyframe(model, cfg, ckf, previous=previous)
        finally:
            set_lifted_readout(model, own)
        evaluated = VoxelOutputs(out.density, out.features)  # what langocc evaluate reads: the voxel volume
    else:
        out = evaluated = predict_keyframe(model, cfg, ckf, previous=previous)  # langocc evaluate's forward and query
    rows = {VOXEL_ROWS[0]: query_points(model, evaluated, pts)[1]}
    if lifted:
        rows.update(lifted_rows(out.point_readout, pts))
    if out.image_features is not None:
        cams = [MapCamera(c, out.image_features[0, i]) for i, c in enumerate(ckf.cameras)]
        rows["checkpoint: its 2D head projected onto LiDAR"] = torch.from_numpy(
            project_teacher_onto_points(pts, ckf.T_world_ego_lidar, cams)[0])
    return rows


@torch.no_grad()
def lifted_rows(readout, pts: np.ndarray, chunk: int = 65536) -> dict[str, torch.Tensor]:
    """A ``lifted_image_head`` model's features at the points split into its two terms (``LiftedPointReadout.parts``):
    ``psi(x) = h(x) + (W_img c(x) + b_img)``, the whole read at the points, the lifted 2D head alone and the 3D
    head's residual alone (each scored by its cosine, so the normalisation does not matter)."""
    p = torch.from_numpy(np.asarray(pts, dtype=np.float32))
    h, lifted = (torch.cat(t) for t in zip(*(readout.parts(0, p[i:i + chunk]) for i in range(0, len(p), chunk))))
    return dict(zip(LIFTED_ROWS, (h + lifted, lifted, h)))


def window_volume(frames: list, t: int, horizon: int, project, grid) -> torch.Tensor:
    """[L, X, Y, Z] grid of ego(t) holding the teacher of keyframes ``t - horizon .. t + horizon`` of one scene
    (clamped, each keyframe once): every keyframe's points brought into ego(t), their features summed per voxel,
    then normalised. ``frames[k] = (points_ego_k, cached keyframe k)``; ``project(k)`` gives keyframe k's
    (features, seen) at its own points."""
    T_ref = invert_transform(np.asarray(frames[t][1].T_world_ego_lidar, dtype=np.float64))
    sums = None
    for k in range(max(t - horizon, 0), min(t + horizon, len(frames) - 1) + 1):
        p_k, ckf_k = frames[k]
        f_k, s_k = project(k)
        p_t = transform_points(T_ref @ np.asarray(ckf_k.T_world_ego_lidar, dtype=np.float64), p_k)
        part = splat_sum(p_t, f_k, s_k, grid)
        sums = part if sums is None else sums.add_(part)
    return as_volume(sums, grid)


LOOK_ALIKE_ROWS = ("camera-only ceiling: look-alikes tied", "camera-only ceiling: look-alikes in random order")


def look_table(info) -> dict[int, tuple]:
    """Instance id -> (kind, rendered colour) from a synthetic scene's instance table (``synthetic_instances.v2``)."""
    table = info.instances or []
    if not table or any("colour" not in r for r in table):
        raise SystemExit(f"--look-alikes: scene {info.scene_name} has no instance table with colours "
                         "(synthetic_instances.v2; rerun langocc synth)")
    return {int(r["id"]): (r["kind"], r["colour"]) for r in table}


LOOK_ALIKE_DRAWS = 64
"""Random orders of the tied instances averaged by the look-alike row."""


def look_alike_groups(labels: np.ndarray, ids: np.ndarray, looks: dict[int, tuple]) -> tuple[np.ndarray, np.ndarray]:
    """(inverse (N,), tied (U,)): each point's index into the unique instance ids, and which of those instances look
    like a positive instance (same (kind, colour))."""
    wanted = {looks[int(i)] for i in np.unique(ids[labels.astype(bool)]) if int(i) in looks}
    uniq, inv = np.unique(ids, return_inverse=True)
    return inv, np.array([int(u) in looks and looks[int(u)] in wanted for u in uniq], dtype=bool)


def look_alike_score(labels: np.ndarray, ids: np.ndarray, looks: dict[int, tuple], rng: np.random.Generator,
                     groups: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(N,) scores of one draw of the camera-only ceiling: the instances that look like a positive instance get the
    scores 1 + rank / n in a random order of those n instances (rank 0..n-1, one score per instance), every other
    point 0. ``groups``: :func:`look_alike_groups` of the same arguments, when already computed."""
    inv, tied = groups if groups is not None else look_alike_groups(labels, ids, looks)
    n = int(tied.sum())
    score = np.zeros(len(tied))
    score[tied] = 1.0 + rng.permutation(n) / max(n, 1)
    return score[inv]


def look_alike_ap(labels, ids, looks, in_grid, vis, entry, seed: int = 0, scene: str = ""):
    """The QueryAPs of the two look-alike rows: tied (every tied instance at score 1) and random order (ap and
    ap_visible averaged over ``LOOK_ALIKE_DRAWS`` random orders); ``scene`` names the sample's scene."""
    rng = np.random.default_rng(seed)
    groups = look_alike_groups(labels, ids, looks)
    tied = query_ap(labels, groups[1][groups[0]].astype(np.float64), in_grid, vis, entry.token, entry.query,
                    entry.split, scene)
    draws = [query_ap(labels, look_alike_score(labels, ids, looks, rng, groups), in_grid, vis, entry.token,
                      entry.query, entry.split, scene) for _ in range(LOOK_ALIKE_DRAWS)]

    def mean(name):
        v = [getattr(d, name) for d in draws]
        return float("nan") if any(x != x for x in v) else float(np.mean(v))

    return tied, dataclasses.replace(draws[0], ap=mean("ap"), ap_visible=mean("ap_visible"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--mcap", type=Path, required=True)
    ap.add_argument("--retrieval", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--retrieval-split", default=None,
                    help="retrieval_anns_<this>.csv (default: --split), e.g. test: the val scenes' other queries")
    ap.add_argument("--grid", action="append", default=None, help="config whose grid to test (repeatable)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="also score this model's 2D head and voxels")
    ap.add_argument("--horizon", type=int, action="append", default=[],
                    help="also the first grid built from the teacher of keyframes t-H..t+H (repeatable)")
    ap.add_argument("--pool", type=int, action="append", default=[],
                    help="also the teacher projection from its maps area-pooled by N x N cells (repeatable)")
    ap.add_argument("--reducer", type=Path, action="append", default=[],
                    help="also the teacher projection through this reducer file (repeatable)")
    ap.add_argument("--look-alikes", action="store_true",
                    help="also the camera-only ceilings: the instances that look like a positive first, tied or in "
                         "random order")
    ap.add_argument("--input-frames", type=int, default=1,
                    help="with --checkpoint (a lifted_image_head model): also the rows of benchmarks/"
                         "temporal_readout.py, the model fed this many keyframes (t and the previous ones)")
    ap.add_argument("--json", type=Path, default=None,
                    help="also write every row's scores with its per-query APs to this JSON file")
    args = ap.parse_args()
    grids = {name: load_config(name).grid for name in (args.grid or ["cpu", "paper"])}
    cache = FeatureCache(args.cache)
    space = TextSpace(cache, {}, cache.meta.feature_dim)
    model = mspace = None
    if args.checkpoint is not None:
        model, mcfg, state = load_for_inference(args.checkpoint)
        mspace = TextSpace(cache, state, int(model.feature_dim))
    if args.input_frames < 1 or (args.input_frames > 1 and not (
            model is not None and model.cfg.lifted_image_head and model.cfg.encoder == "voxel_sampling")):
        raise SystemExit(f"--input-frames {args.input_frames}: needs >= 1, and > 1 needs a --checkpoint of a "
                         f"model.lifted_image_head model on voxel_sampling")
    mtext: dict[str, np.ndarray] = {}
    reducers = {}  # row name -> Reducer: the teacher projection through it, scored against the reduced queries
    rtext: dict[tuple[str, str], np.ndarray] = {}  # (row name, query) -> the query in that reducer's space
    for path in args.reducer:
        try:
            r = Reducer.load(path)
            r.check_input(cache.meta.teacher_id, cache.meta.feature_dim, what=f"cache {args.cache}")
        except (ConfigError, DataError) as exc:
            raise SystemExit(f"--reducer {path}: {exc}") from None
        reducers[f"teacher projection through the L'={r.dim} reducer {path.name}"] = r
    entries = defaultdict(list)
    for e in read_benchmark(args.retrieval, args.retrieval_split or args.split):
        entries[e.token].append(e)
    mcaps = _mcap_index(args.mcap)
    text: dict[str, np.ndarray] = {}
    per = defaultdict(list)
    for entry in cache.scenes():
        if entry.split != args.split:
            continue
        by_token = {kf.sample_token: kf for kf in cache.load_scene(entry).keyframes}
        with open_scene(mcaps[entry.scene_name]) as mscene:
            frames, queries = [], []  # (points in ego, cached keyframe) per keyframe; (index, entries) to score
            looks = look_table(mscene.info) if args.look_alikes else None
            point_ids: dict[int, np.ndarray] = {}
            for gkf in mscene.keyframes():
                ckf = by_token.get(gkf.sample_token)
                if ckf is None:
                    continue
                es = entries.get(gkf.sample_token, []) + entries.get(gkf.lidar.sample_data_token, [])
                if es:
                    queries.append((len(frames), es))
                    if looks is not None:
                        if gkf.lidar.instance_ids is None:
                            raise SystemExit(f"--look-alikes: {gkf.sample_token} has no LiDAR instance ids "
                                             "(a synthetic world's MCAP is needed)")
                        point_ids[len(frames)] = np.asarray(gkf.lidar.instance_ids, dtype=np.int64)
                frames.append((transform_points(gkf.lidar.T_ego_lidar, np.asarray(gkf.lidar.points)[:, :3]), ckf))
        projected: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        def project(k: int) -> tuple[np.ndarray, np.ndarray]:
            if k not in projected:  # kept as float16: a whole scene's projections in memory
                f_k, s_k = project_teacher_onto_points(frames[k][0], frames[k][1].T_world_ego_lidar, frames[k][1].cameras)
                projected[k] = (f_k.astype(np.float16), s_k)
            return projected[k]

        for t, es in queries:
            pts, ckf = frames[t]
            feats, seen = project_teacher_onto_points(pts, ckf.T_world_ego_lidar, ckf.cameras)
            if args.horizon:  # the windows reuse it
                projected.setdefault(t, (feats.astype(np.float16), seen))
            scored = {"teacher projection": torch.from_numpy(feats)}
            reduced_rows = {name: torch.from_numpy(r.reduce(feats)) for name, r in reducers.items()}
            maps = [torch.from_numpy(c.feature_map()).permute(2, 0, 1)[None] for c in ckf.cameras] if args.pool else []
            for n in args.pool:  # what the teacher leaves at a coarser map (a 2D head's, say)
                cams = [MapCamera(c, F.avg_pool2d(m, n, ceil_mode=True)[0]) for c, m in zip(ckf.cameras, maps)]
                f_n, _ = project_teacher_onto_points(pts, ckf.T_world_ego_lidar, cams)  # seen: the same points
                scored[f"teacher projection, maps pooled {n}x{n} {tuple(cams[0].fmap.shape[-2:])}"] = torch.from_numpy(f_n)
            for name, g in grids.items():
                vol = splat(pts, feats, seen, g)
                scored[f"{name} grid {tuple(g.shape)}, trilinear"] = sample_volume(vol, torch.from_numpy(pts).float(), g)
                scored[f"{name} grid {tuple(g.shape)}, nearest"] = nearest(vol, pts, g)
            first = next(iter(grids))
            for h in args.horizon:
                vol = window_volume(frames, t, h, project, grids[first])
                scored[f"{first} grid, teacher of keyframes t-{h}..t+{h}, trilinear"] = sample_volume(
                    vol, torch.from_numpy(pts).float(), grids[first])
            in_grid = points_in_grid(pts, grids[first].bounds)
            previous = input_keyframes([f[1] for f in frames], t, mcfg.data.num_input_frames)[1:] if model else []
            own = model_rows(model, mcfg, ckf, pts, previous) if model is not None else {}
            if model is not None and args.input_frames > 1:
                more = input_keyframes([f[1] for f in frames], t, args.input_frames)[1:]
                own.update(temporal_rows(model, mcfg, ckf, more, pts))
            if mspace is not None and mspace.reduced:  # what the checkpoint's reducer leaves of the teacher
                own[REDUCED_TEACHER_ROW] = torch.from_numpy(mspace.to_model(feats))
            for e in es:
                if e.query not in text:
                    text[e.query] = space.cache_text([e.query])[0]
                    if mspace is not None:
                        mtext[e.query] = mspace.model_text([e.query])[0]
                    for name, r in reducers.items():  # each reducer's space: the query reduced once
                        rtext[name, e.query] = r.reduce(text[e.query][None])[0]
                labels, vis = e.labels(len(pts)), e.visible_indices(len(pts))
                if looks is not None:
                    pair = look_alike_ap(labels, point_ids[t], looks, in_grid, vis, e, scene=entry.scene_name)
                    for name, q in zip(LOOK_ALIKE_ROWS, pair):
                        per[name].append(q)
                for name, f in {**scored, **reduced_rows, **own}.items():
                    q_emb = mtext[e.query] if name in own else rtext.get((name, e.query), text[e.query])
                    cos = (F.normalize(f.float(), dim=1).numpy() @ q_emb).astype(np.float64)
                    # the voxels score every point, as in langocc evaluate; a projection only the seen ones
                    score = similarity_to_score(cos) if name in VOXEL_ROWS else np.where(seen, similarity_to_score(cos), 0.0)
                    per[name].append(query_ap(labels, score, in_grid, vis, e.token, e.query, e.split,
                                              entry.scene_name))
    rows = {name: retrieval_scores(q) for name, q in per.items()}
    for name, r in rows.items():
        print(f"{name:48s} mAP (v) {100 * r.map_visible:5.1f}   ({r.n_queries} queries)")
    if args.look_alikes:  # the same rows on the queries whose positives have look-alikes, and on the others
        alike = [q.ap_visible < 1.0 for q in per[LOOK_ALIKE_ROWS[0]]]  # nan (no visible positive) counts in no mean
        for name, qs in per.items():
            parts = [retrieval_scores([q for q, a in zip(qs, alike) if a == want]) for want in (True, False)]
            print(f"{name:48s} mAP (v) {100 * parts[0].map_visible:5.1f} on the {sum(alike)} queries with look-alikes, "
                  f"{100 * parts[1].map_visible:5.1f} on the others")
    if args.json is not None:
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps({name: r.to_dict() for name, r in rows.items()}, indent=1))
        tmp.replace(args.json)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
