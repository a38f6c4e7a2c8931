"""Does geometry emerge from feature rendering alone? Train (or reuse) runs and score their density on held-out scenes.

For each ``--horizon`` value: ``langocc train`` on the cache with ``data.horizon=H`` (plus ``--set`` overrides),
then the geometric IoU of the density against Occ3D GT within mask_camera on the ``--split`` scenes, for a tau
sweep, next to the image-free baselines (:mod:`langocc.pipeline.train.geometry`). Prints one table and writes
``OUT/geometry.json``. Example (the numbers in docs/training.md)::

    python benchmarks/train_geometry.py --cache QS/cache --mcap QS/mcap --reducer QS/reducer.pt \
        --config cpu --out /tmp/geo --horizon 0 --horizon 4
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from oracle_geometry import add_run_args  # benchmarks/ is on sys.path when run as a script

from langocc.cli.train import parse_overrides
from langocc.config import load_config
from langocc.pipeline.train.geometry import geometry_report
from langocc.pipeline.train.run import train_from_cache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_args(ap)
    ap.add_argument("--horizon", type=int, action="append", help="repeatable; default: the config's")
    ap.add_argument("--split", default="val")
    ap.add_argument("--tau", type=float, default=0.5)
    ap.add_argument("--reuse", action="store_true", help="score existing RUN/checkpoint.pt without training")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    horizons = args.horizon or [None]
    rows = []
    for H in horizons:
        over = parse_overrides(tuple(args.overrides))
        if H is not None:
            over.setdefault("data", {})["horizon"] = H
        cfg = load_config(args.config, over)
        run = out / f"h{cfg.data.horizon}"
        t0 = time.time()
        if not (args.reuse and (run / "checkpoint.pt").is_file()):
            res = train_from_cache(cfg, Path(args.cache), run, reducer_path=args.reducer, progress=True)
            train_s, steps = time.time() - t0, res.steps
        else:
            train_s, steps = float("nan"), -1
        rep = geometry_report(run / "checkpoint.pt", Path(args.cache), Path(args.mcap), split=args.split, tau=args.tau)
        d = rep.to_dict()
        d.update(horizon=cfg.data.horizon, train_seconds=train_s, steps=steps)
        rows.append(d)
        (run / "geometry.json").write_text(json.dumps(d, indent=1))
        print(f"H={cfg.data.horizon:2d} steps={steps} train={train_s:.0f}s  IoU@tau={args.tau}: {d['iou_at_tau']:.3f}  "
              f"best IoU {d['best_iou']:.3f} (tau {d['best_tau']})  best baseline {d['best_baseline']} "
              f"{d['best_baseline_iou']:.3f}  baselines {json.dumps({k: round(v['iou'], 3) for k, v in d['baselines'].items()})}"
              f"  depth {json.dumps({k: round(v, 3) for k, v in d['depth'].items()})}",
              flush=True)
    (out / "geometry.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
