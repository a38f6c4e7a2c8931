"""The trainer with the authors' settings: the RGB baseline (rgb_l1, ``model.rgb_render: authors``) and the
per-epoch learning-rate schedule read off the epoch plan."""
import math

import pytest
from fake_cache import two_scene_source

from langocc.config import load_config
from langocc.pipeline.train.schedule import authors_lr_at, epoch_starts
from langocc.pipeline.train.trainer import Trainer


def _tiny(**over):
    base = {"model": {"feature_dim": 8}, "data": {"rays_per_sample": 128},
            "train": {"max_steps": 3, "checkpoint_every": 100, "log_every": 1}}
    for key, value in over.items():
        base[key] = {**base.get(key, {}), **value}
    return load_config("tiny", base)


def test_rgb_baseline_trains_with_the_authors_colours_and_l1(tmp_path):
    runs = {}
    for render, loss in (("authors", "rgb_l1"), ("ray_sigmoid", "rgb_mse")):
        cfg = _tiny(model={"rgb_head": True, "rgb_render": render}, loss={"name": loss})
        runs[render] = Trainer(cfg, two_scene_source(), tmp_path / render).fit()
    for r in runs.values():
        assert r.steps == 3 and all(math.isfinite(h["loss"]) for h in r.history)
    # L1 of colours in [0, 1]: at most 1; the two variants are different objectives
    assert all(0.0 <= h["loss"] <= 1.0 for h in runs["authors"].history)
    assert runs["authors"].history[0]["loss"] != pytest.approx(runs["ray_sigmoid"].history[0]["loss"])


def test_trainer_runs_the_authors_schedule_over_its_epoch_plan(tmp_path):
    cfg = _tiny(train={"lr_schedule": "authors", "hold_epochs": 0, "epochs": 2, "max_steps": 7, "warmup_steps": 2,
                       "ema_ramp": "authors"})
    t = Trainer(cfg, two_scene_source(), tmp_path / "run")
    steps = [t.epoch_plan(e).n_steps for e in range(2)]
    assert steps == [6, 6]
    assert t.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * cfg.train.lr)  # step 0
    result = t.fit()
    kw = dict(lr=cfg.train.lr, min_lr=cfg.train.min_lr, warmup_steps=2, warmup_ratio=1e-3, hold_epochs=0,
              starts=epoch_starts(steps), total_steps=12)
    # each record holds the rate of the next step
    assert [h["lr"] for h in result.history] == pytest.approx([authors_lr_at(s + 1, **kw) for s in range(7)])
    mid = cfg.train.min_lr + (cfg.train.lr - cfg.train.min_lr) * 0.5
    assert result.history[5]["lr"] == pytest.approx(mid)  # step 6 opens epoch 1: half way down the cosine
    assert t.ema.ramp == "authors" and t.ema.updates == 7
