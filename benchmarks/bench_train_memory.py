"""Peak RSS of the trainer's data path for 1x vs 4x the data: memory must not grow with the dataset.

Builds two caches from ``--cache`` in a temp folder: ``1x`` = its training scenes, ``4x`` = every training scene
four times (shard files copied under new scene names, manifest rewritten). In a fresh subprocess per cache, one
epoch is streamed exactly as the trainer does (plan -> temporal windows -> samples with rays -> shuffle buffer ->
collated batches); ``--mode train`` also runs the tiny model's training steps. Prints both peaks and their ratio
(target: 4x within 10% of 1x)::

    python benchmarks/bench_train_memory.py --cache QS/cache --config cpu
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_cache(src: Path, dst: Path, repeat: int, split: str) -> int:
    m = json.loads((src / "manifest.json").read_text())
    shards = []
    for rep in range(repeat):
        for s in m["shards"]:
            if s["split"] != split:
                continue
            name = f"{s['scene_name']}-r{rep}"
            rel = f"shards/{name}.arrow"
            (dst / "shards").mkdir(parents=True, exist_ok=True)
            os.link(src / s["file"], dst / rel) if os.stat(src).st_dev == os.stat(dst).st_dev else shutil.copy(
                src / s["file"], dst / rel)
            shards.append(dict(s, scene_name=name, scene_token=f"{s['scene_token']}-r{rep}", file=rel))
    for extra in ("text_embeddings.arrow", "cache_config.json"):
        if (src / extra).exists():
            shutil.copy(src / extra, dst / extra)
    m["shards"] = shards
    m["n_rows"] = sum(int(s.get("n_rows", s["n_keyframes"] * 6)) for s in shards)
    (dst / "manifest.json").write_text(json.dumps(m))
    return sum(s["n_keyframes"] for s in shards)


def child(cache: str, config: str, mode: str, overrides: str) -> None:
    import numpy as np

    from langocc.cli.train import parse_overrides
    from langocc.config import load_config
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.train.batch import build_sample, collate, ray_limits
    from langocc.pipeline.train.run import fit_config_to_cache, train_from_cache
    from langocc.pipeline.train.source import CacheSource
    from langocc.pipeline.train.stream import derive_seed, plan_epoch, stream_samples

    cfg = load_config(config, parse_overrides(tuple(overrides.split()) if overrides else ()))
    t0 = time.time()
    if mode == "train":
        tmp = tempfile.mkdtemp()
        cfg.train.max_steps, cfg.train.epochs = None, 1
        res = train_from_cache(cfg, Path(cache), Path(tmp) / "run")
        n = res.steps
        shutil.rmtree(tmp)
    else:
        fc = FeatureCache(cache)
        cfg, _ = fit_config_to_cache(cfg, fc)
        src = CacheSource(fc, cfg.data.split)
        plan = plan_epoch(src.lengths(), seed=0, epoch=0, batch_size=cfg.train.batch_size,
                          shuffle_buffer=cfg.data.shuffle_buffer)

        def build(key, frames):
            return build_sample(key, frames, horizon=cfg.data.horizon, n_rays=cfg.data.rays_per_sample,
                                source=cfg.data.ray_source, image_size=tuple(cfg.model.image_size),
                                rng=np.random.default_rng(derive_seed(0, key.scene_name, key.index)),
                                **ray_limits(cfg))

        n, group = 0, []
        for s in stream_samples(plan, src.iter_keyframes, build, cfg.data.horizon):
            group.append(s)
            if len(group) == cfg.train.batch_size:
                collate(group)
                group, n = [], n + 1
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"peak_rss_mib": peak_kib / 1024, "batches": n, "seconds": time.time() - t0}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--mode", choices=["stream", "train"], default="stream")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--split", default="train")
    if len(sys.argv) == 6 and sys.argv[1] == "--child":  # internal: one measurement in a fresh process
        child(*sys.argv[2:])
        return
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=str(Path(args.cache).resolve().parent)) as tmp:
        res = {}
        for rep in (1, 4):
            dst = Path(tmp) / f"{rep}x"
            kfs = make_cache(Path(args.cache), dst, rep, args.split)
            out = subprocess.run([sys.executable, __file__, "--child", str(dst), args.config, args.mode,
                                  " ".join(args.overrides)], capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"child failed:\n{out.stderr[-3000:]}")
            res[rep] = json.loads(out.stdout.strip().splitlines()[-1])
            res[rep]["keyframes"] = kfs
            print(f"{rep}x data: {kfs} keyframes, {res[rep]['batches']} batches, peak RSS "
                  f"{res[rep]['peak_rss_mib']:.0f} MiB ({res[rep]['seconds']:.0f} s)", flush=True)
        ratio = res[4]["peak_rss_mib"] / res[1]["peak_rss_mib"]
        print(f"peak RSS ratio 4x / 1x = {ratio:.3f} (target <= 1.10)")


if __name__ == "__main__":
    main()
