"""Does the rendering loss keep a good geometry it is started from? A supervised init, then rendering only.

The paper does not train from random weights: it starts from a BEVStereo checkpoint trained with 3D labels and
LiDAR depth. No such checkpoint exists for the synthetic world, so this benchmark makes a stand-in and asks what the
self-supervised loss does with it:

1. **init** (``OUT/init``): ``--config`` trained on the training scenes with its rendering loss **plus** a binary
   cross-entropy ``w * BCE`` of the density head (``w`` = ``--bce-weight``, ``--init-steps`` steps) against

   * ``--init occ3d``: the Occ3D GT resampled to the model grid, ``mean_v BCE(V_sigma(v), G(v))``, ``G`` =
     :func:`oracle_geometry.gt_density_volume` (volume share of GT-occupied Occ3D voxels, solid below the ground).
     Uses 3D labels: a stand-in for a supervised initialisation, not LangOcc's training;
   * ``--init lidar-carving``: the voxels that the LiDAR returns of each sample's temporal window mark occupied and
     their beams free (``loss.lidar_carving_weight``, :mod:`langocc.lidar_carving`): no labels, only the LiDAR
     that the paper's BEVStereo initialisation is also trained with (its depth supervision).
2. **fine-tune** (``OUT/finetune``): ``train.init_from`` = the init (its weights; fresh optimiser and schedule),
   ``--config``'s rendering loss alone (``--set`` overrides apply here too; ``--finetune-set`` only here), for
   ``train.max_steps`` steps, a checkpoint every ``--every`` steps.
3. **score**: the geometric IoU on the ``--split`` scenes (:func:`langocc.pipeline.train.geometry.geometry_report`,
   the numbers of ``train_geometry.py``) of the init and of every fine-tune checkpoint, with the training loss
   logged at those steps: if the IoU falls while the rendering loss falls, the loss pulls away from the truth.

Prints one table and writes ``OUT/supervised_init.json``; a finished phase is not retrained (delete its folder)::

    python benchmarks/supervised_init.py --cache QS/cache --mcap QS/mcap --reducer QS/reducer.pt --config cpu \
        --out /tmp/sup_init --init-steps 150 --set train.max_steps=150 --set train.num_threads=1 \
        --set train.max_minutes=null
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_geometry import add_run_args, gt_volume_lookup  # noqa: E402

from langocc.cli.train import parse_overrides  # noqa: E402
from langocc.config import load_config  # noqa: E402
from langocc.model import LangOccNet  # noqa: E402
from langocc.pipeline.feature_cache import FeatureCache  # noqa: E402
from langocc.pipeline.train.geometry import geometry_report  # noqa: E402
from langocc.pipeline.train.run import check_cache_fits, fit_config_to_cache  # noqa: E402
from langocc.pipeline.train.source import CacheSource  # noqa: E402
from langocc.pipeline.train.trainer import Trainer  # noqa: E402
from langocc.reducer import Reducer  # noqa: E402


def density_bce(density: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean_v [-G log p - (1 - G) log (1 - p)]`` of the density ``p`` in [0, 1] against the GT share ``G``."""
    return F.binary_cross_entropy(density.float().clamp(1e-6, 1 - 1e-6), target.to(density.device).float())


class _KeepOutputs(LangOccNet):
    """:class:`LangOccNet` that keeps its last forward's density for the supervised loss."""

    last_density = None

    def forward(self, images, K, T_ego_cam):
        out = super().forward(images, K, T_ego_cam)
        self.last_density = out.density
        return out


class SupervisedInitTrainer(Trainer):
    """The usual forward + render + loss, plus ``bce_weight * density_bce`` against the batch's GT volumes."""

    def __init__(self, *args, gt_of, bce_weight: float, **kwargs):
        super().__init__(*args, model_factory=_KeepOutputs, **kwargs)
        self.gt_of, self.bce_weight = gt_of, bce_weight

    def loss_of(self, batch, training: bool = True):
        loss, stats = super().loss_of(batch, training)
        gt = torch.stack([self.gt_of(k.scene_name, t) for k, t in zip(batch.keys, batch.sample_tokens)])
        bce = density_bce(self.model.last_density, gt)
        stats["bce"] = float(bce.detach())
        return loss + self.bce_weight * bce, stats


def _losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(ap)
    ap.add_argument("--init", choices=("occ3d", "lidar-carving"), default="occ3d",
                    help="what the init's density BCE is against (module docstring)")
    ap.add_argument("--init-steps", type=int, default=150)
    ap.add_argument("--bce-weight", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=50, help="fine-tune checkpoint (and score) every N steps")
    ap.add_argument("--split", default="val")
    ap.add_argument("--tau", type=float, default=0.1)
    ap.add_argument("--finetune-set", dest="ft_overrides", action="append", default=[])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    out = Path(args.out)
    cache = FeatureCache(args.cache)
    reducer = Reducer.load(args.reducer) if args.reducer else None
    reduce = reducer.reduce if reducer is not None else None
    over = parse_overrides(tuple(args.overrides))
    init_over = {**over, "train": {**over.get("train", {}), "max_steps": args.init_steps}}
    if args.init == "lidar-carving":
        init_over["loss"] = {**over.get("loss", {}), "lidar_carving_weight": args.bce_weight}
    cfg_init = load_config(args.config, init_over)
    cfg_init, extra = fit_config_to_cache(cfg_init, cache, reducer)
    init_ckpt = out / "init" / "checkpoint.pt"
    ft_over = parse_overrides(tuple(args.overrides) + tuple(args.ft_overrides))
    ft_over["train"] = {**ft_over.get("train", {}), "init_from": str(init_ckpt), "checkpoint_every": args.every,
                        "keep_checkpoints": 1000}
    cfg_ft, _ = fit_config_to_cache(load_config(args.config, ft_over), cache, reducer)
    source = CacheSource(cache, cfg_init.data.split)
    check_cache_fits(cfg_init, source)
    gt_of = gt_volume_lookup(Path(args.mcap), cfg_init.grid, source)

    if not init_ckpt.is_file():
        if args.init == "occ3d":
            SupervisedInitTrainer(cfg_init, source, out / "init", reduce=reduce, extra_state=extra, progress=True,
                                  gt_of=gt_of, bce_weight=args.bce_weight).fit()
        else:
            Trainer(cfg_init, source, out / "init", reduce=reduce, extra_state=extra, progress=True).fit()
    ft_dir = out / "finetune"
    if not (ft_dir / "checkpoint.pt").is_file():
        Trainer(cfg_ft, source, ft_dir, reduce=reduce, extra_state=extra, progress=True).fit()

    points = [("init", 0, init_ckpt, _losses(out / "init").get(args.init_steps))]
    ft_loss = _losses(ft_dir)
    for ck in sorted((ft_dir / "checkpoints").glob("step_*.pt")):
        step = int(ck.stem.split("_")[1])
        points.append(("finetune", step, ck, ft_loss.get(step)))
    rows = []
    print(f"{'phase':9s} {'step':>5s} {'loss':>7s} {'IoU@' + str(args.tau):>9s} {'best IoU (tau)':>15s} "
          f"{'depth d<1.25':>12s} {'opacity':>7s}", flush=True)
    for phase, step, ck, loss in points:
        d = geometry_report(ck, Path(args.cache), Path(args.mcap), split=args.split, tau=args.tau).to_dict()
        d.update(phase=phase, step=step, train_loss=loss, checkpoint=str(ck))
        rows.append(d)
        loss_s = f"{loss:7.4f}" if loss is not None else "      -"
        print(f"{phase:9s} {step:5d} {loss_s} {d['iou_at_tau']:9.3f} {d['best_iou']:8.3f} ({d['best_tau']:<5g}) "
              f"{d['depth'].get('delta_1.25', float('nan')):12.3f} {d['depth'].get('opacity_mean', float('nan')):7.3f}",
              flush=True)
    (out / "supervised_init.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
