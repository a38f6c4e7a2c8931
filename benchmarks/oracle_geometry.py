"""Does the rendering loss prefer the true geometry? The training loss with the GT occupancy as density vs learned.

Trains ``--config`` twice from the same initial weights on the same batches and rays (same seed): once as usual
(the network learns density and features) and once with the network's density replaced by the Occ3D GT of each
training keyframe (the network then learns only the features). The GT volume is :func:`gt_density_volume`: the
share of each model voxel covered by GT-occupied Occ3D voxels, solid below the lowest occupied voxel of each
column (Occ3D leaves the ground's inside free and unobserved; a renderer needs it), times ``--sigma``. Prints both
loss curves side by side, their ratio per logged step, and the mean ratio after warm-up and per quarter of the run,
and writes ``OUT/oracle_geometry.json`` (``--report-only``: the same from OUT's two runs, without training).

``--runs gt_geometry`` trains the GT-geometry run alone (its checkpoint, ``OUT/gt_geometry/checkpoint.pt``, can be
scored by ``langocc evaluate`` for retrieval: the features a rendering-trained network learns when the geometry is
right; its density head is the initial one).

A ratio above 1 at every step means that, at this budget, the loss is lower with the geometry the network finds than
with the true one: training longer or better on this loss does not lead towards the GT geometry. Example (the figure in
docs/training.md)::

    python benchmarks/oracle_geometry.py --cache W/cache --mcap W/mcap --reducer W/reducer.pt --config cpu \
        --out /tmp/oracle_geo --set train.max_steps=150 --set train.num_threads=1
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from langocc.cli.train import parse_overrides
from langocc.config import GridConfig, load_config
from langocc.model import LangOccNet
from langocc.model.langocc_net import VoxelOutputs
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.mcap_reader import list_scenes
from langocc.pipeline.train.geometry import OCC3D_BOUNDS, OCC3D_SHAPE, _gt_by_token
from langocc.pipeline.train.run import check_cache_fits, fit_to_cache_and_reducer
from langocc.pipeline.train.source import CacheSource
from langocc.pipeline.train.trainer import Trainer


def gt_density_volume(occupied: np.ndarray, grid: GridConfig, sub: int = 5,
                      occ_bounds=OCC3D_BOUNDS, occ_shape=OCC3D_SHAPE, solid_below: bool = True) -> np.ndarray:
    """GT occupancy on the model grid: ``V[v] = mean_{p in S(v)} occ(p)`` over ``sub^3`` regularly spaced points
    ``S(v)`` inside model voxel ``v``, where ``occ`` is the Occ3D occupancy ``occupied`` (bool, Occ3D shape), made
    solid below the lowest occupied voxel of each column when ``solid_below`` (False: any Occ3D-shaped bool volume,
    e.g. ``mask_camera``, resampled as it is). Points outside the Occ3D grid count as free. With ``sub = 5`` this is
    the exact volume share on the cpu preset's grid (1 m cells over 0.4 m Occ3D voxels). Returns [X, Y, Z] float32."""
    occ = occupied
    if solid_below:
        has = occ.any(-1)
        lowest = np.where(has, occ.argmax(-1), 0)
        occ = occ | (np.arange(occ.shape[-1])[None, None, :] < lowest[..., None])
    lo, hi = np.asarray(grid.bounds[:3], float), np.asarray(grid.bounds[3:], float)
    o_lo, o_hi = np.asarray(occ_bounds[:3], float), np.asarray(occ_bounds[3:], float)
    index, inside = [], []
    for a in range(3):  # the sub-voxel points form a separable lattice: one index array per axis
        n = grid.shape[a]
        p = lo[a] + (np.arange(n * sub) + 0.5) * (hi[a] - lo[a]) / (n * sub)
        i = np.floor((p - o_lo[a]) / ((o_hi[a] - o_lo[a]) / occ_shape[a])).astype(int)
        inside.append((i >= 0) & (i < occ_shape[a]))
        index.append(np.clip(i, 0, occ_shape[a] - 1))
    fine = occ[np.ix_(*index)] & inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]
    X, Y, Z = grid.shape
    return fine.reshape(X, sub, Y, sub, Z, sub).mean(axis=(1, 3, 5)).astype(np.float32)


def add_run_args(ap: argparse.ArgumentParser) -> None:
    """The options of the geometry benchmarks that train on a cache and score against its world's Occ3D GT:
    ``--cache --mcap [--reducer] [--config] --out [--set key=value ...]``."""
    ap.add_argument("--cache", required=True)
    ap.add_argument("--mcap", required=True, help="MCAP dir ingested with --occ3d (ground truth)")
    ap.add_argument("--reducer", default=None)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value")


def gt_volume_lookup(mcap_dir: Path, grid: GridConfig, source: CacheSource) -> Callable[[str, str], torch.Tensor]:
    """``gt_of(scene_name, sample_token)`` -> :func:`gt_density_volume` [X, Y, Z] of that keyframe, read from the
    scene's MCAP (ingested with ``--occ3d``) and kept for the 3 latest scenes (the shuffle buffer spans 2-3 scenes at a
    time). Exits with a message naming the first training scene that has no MCAP in ``mcap_dir``."""
    have = {Path(p).stem for p in list_scenes(mcap_dir)}
    missing = [s.scene_name for s in source.lengths() if s.scene_name not in have]
    if missing:
        raise SystemExit(f"{mcap_dir}: no MCAP for scene {missing[0]}")
    loaded: dict[str, dict] = {}  # scene -> token -> volume

    def gt_of(scene_name: str, token: str) -> torch.Tensor:
        if scene_name not in loaded:
            if len(loaded) >= 3:
                loaded.pop(next(iter(loaded)))
            loaded[scene_name] = {tok: torch.from_numpy(gt_density_volume(occ, grid))
                                  for tok, (occ, _) in _gt_by_token(Path(mcap_dir), [scene_name]).items()}
        return loaded[scene_name][token]
    return gt_of


class GTGeometryNet(LangOccNet):
    """:class:`LangOccNet` whose density is replaced by ``self.gt`` [B, X, Y, Z] (set before each forward)."""

    gt: Optional[torch.Tensor] = None

    def forward(self, images, K, T_ego_cam):
        out = super().forward(images, K, T_ego_cam)
        gt = VoxelOutputs(self.gt.to(out.density), basis=out.basis, projection=out.projection)
        gt.image_features = out.image_features  # model.image_head's 2D prediction (loss.image_distill_weight)
        return gt


class GTGeometryTrainer(Trainer):
    """Sets the batch's GT volumes on the model before the usual forward + render + loss."""

    def __init__(self, *args, gt_of, **kwargs):
        super().__init__(*args, model_factory=GTGeometryNet, **kwargs)
        self.gt_of = gt_of

    def loss_of(self, batch, training: bool = True):
        self.model.gt = torch.stack([self.gt_of(k.scene_name, t) for k, t in zip(batch.keys, batch.sample_tokens)])
        return super().loss_of(batch, training)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(ap)
    ap.add_argument("--sigma", type=float, default=1.0, help="density of a fully occupied model voxel (default 1)")
    ap.add_argument("--report-only", action="store_true", help="print the table from OUT's two runs, train nothing")
    ap.add_argument("--runs", default="learned,gt_geometry",
                    help="comma-separated runs to train (default both; the table needs both in OUT)")
    args = ap.parse_args()
    runs = set(args.runs.split(","))
    if runs - {"learned", "gt_geometry"}:
        ap.error(f"--runs: unknown run(s) {sorted(runs - {'learned', 'gt_geometry'})}")
    logging.basicConfig(level=logging.WARNING)
    out = Path(args.out)
    cfg = load_config(args.config, parse_overrides(tuple(args.overrides)))
    cache = FeatureCache(args.cache)
    cfg, extra, reduce = fit_to_cache_and_reducer(cfg, cache, args.reducer)
    source = CacheSource(cache, cfg.data.split)
    check_cache_fits(cfg, source)
    gt_volume = gt_volume_lookup(Path(args.mcap), cfg.grid, source)

    def gt_of(scene_name: str, token: str) -> torch.Tensor:
        return gt_volume(scene_name, token) * args.sigma

    if not args.report_only:
        if "learned" in runs:
            Trainer(cfg, source, out / "learned", reduce=reduce, extra_state=extra, progress=True).fit()
        if "gt_geometry" in runs:
            GTGeometryTrainer(cfg, source, out / "gt_geometry", reduce=reduce, extra_state=extra, progress=True,
                              gt_of=gt_of).fit()
    if not all((out / run / "metrics.jsonl").exists() for run in ("learned", "gt_geometry")):
        print(f"trained {sorted(runs)} in {out}; the comparison table needs both runs there")
        return
    a, b = ({r["step"]: r for r in map(json.loads, (out / run / "metrics.jsonl").read_text().splitlines())}
            for run in ("learned", "gt_geometry"))
    steps = sorted(set(a) & set(b))
    print(f"{'step':>5s} {'learned':>8s} {'GT geom':>8s} {'ratio':>6s}  opacity learned / GT")
    for s in steps:
        print(f"{s:5d} {a[s]['loss']:8.4f} {b[s]['loss']:8.4f} {b[s]['loss'] / a[s]['loss']:6.3f}  "
              f"{a[s]['opacity']:.3f} / {b[s]['opacity']:.3f}")
    edges = np.linspace(0, max(steps), 5)
    parts = [[s for s in steps if s > cfg.train.warmup_steps and lo < s <= hi] for lo, hi in zip(edges[:-1], edges[1:])]
    summary = []
    for name, part in [("after warm-up", sum(parts, []))] + [(f"quarter {q + 1}", p) for q, p in enumerate(parts)]:
        if not part:
            continue
        la, lb = float(np.mean([a[s]["loss"] for s in part])), float(np.mean([b[s]["loss"] for s in part]))
        higher = sum(b[s]["loss"] > a[s]["loss"] for s in part)
        summary.append({"part": name, "first_step": part[0], "last_step": part[-1], "learned": la, "gt_geometry": lb,
                        "ratio": lb / la, "gt_higher_steps": higher, "n_steps": len(part)})
        print(f"{name} (steps {part[0]}-{part[-1]}): mean loss learned {la:.4f}, GT geometry {lb:.4f}, "
              f"ratio GT / learned {lb / la:.3f}; GT geometry higher at {higher} of {len(part)} logged steps")
    (out / "oracle_geometry.json").write_text(json.dumps(
        {"sigma": args.sigma, "steps": steps, "learned": [a[s]["loss"] for s in steps],
         "gt_geometry": [b[s]["loss"] for s in steps], "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
