"""Run by tests/train/test_train_ddp.py under torchrun (2 processes, gloo, CPU): train the tiny model on in-memory
scenes and write what each rank saw and its final weights' checksum to OUT/rank<r>.json."""
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, str(Path(__file__).parent))
from fake_cache import CountingScenes, make_scene  # noqa: E402

from langocc.config import load_config  # noqa: E402
from langocc.pipeline.train.trainer import Trainer  # noqa: E402


def main(out: str) -> None:
    over = {"model": {"feature_dim": 8}, "data": {"rays_per_sample": 64},
            "train": {"max_steps": 3, "checkpoint_every": 2, "log_every": 1, "num_threads": 1, "device": "cpu"}}
    cfg = load_config("tiny", over)
    src = CountingScenes([make_scene(f"s{i}", n_keyframes=3, seed=i, image_hw=(64, 112), n_points=600)
                          for i in range(4)])
    tr = Trainer(cfg, src, Path(out) / "run")
    res = tr.fit()
    rank = dist.get_rank()
    checksum = float(sum(p.detach().double().sum() for p in tr.model.parameters()))
    seen = sorted({name for name, _ in src.reads})
    Path(out, f"rank{rank}.json").write_text(json.dumps({
        "rank": rank, "world": dist.get_world_size(), "steps": res.steps, "checksum": checksum, "scenes": seen,
        "backend": dist.get_backend(), "ddp": isinstance(tr.net, torch.nn.parallel.DistributedDataParallel)}))
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:])
