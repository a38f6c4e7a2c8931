"""The authors' learning-rate schedule (``train.lr_schedule: authors``, the paper preset) and ``cosine_steps``."""
import math
from types import SimpleNamespace

import pytest
import torch

from langocc.config import load_config
from langocc.errors import ConfigError
from langocc.pipeline.train.schedule import authors_lr_at, epoch_starts, make_scheduler, scheduler_from_config

LR, MIN_LR = 1e-4, 1e-6
STEPS_PER_EPOCH, EPOCHS = 1000, 18


def _lr(step: int) -> float:
    return authors_lr_at(step, lr=LR, min_lr=MIN_LR, warmup_steps=200, warmup_ratio=1e-3, hold_epochs=7,
                         starts=epoch_starts([STEPS_PER_EPOCH] * EPOCHS), total_steps=STEPS_PER_EPOCH * EPOCHS)


def _mmcv_like(lr, min_lr_ratio, start_at, warmup_iters, warmup_ratio, max_epochs, iters_per_epoch):
    """What mmcv's by-epoch LrUpdaterHook does with the authors' CustomCosineAnealing (written out from its
    hooks: before_train_epoch sets the regular rate, before_train_iter the linear warmup)."""
    def annealing_cos(start, end, factor):
        return end + 0.5 * (start - end) * (math.cos(math.pi * factor) + 1)

    out, it = [], 0
    for epoch in range(max_epochs):
        regular = lr if epoch < start_at else annealing_cos(lr, lr * min_lr_ratio,
                                                            (epoch - start_at) / (max_epochs - start_at))
        cur = regular
        for _ in range(iters_per_epoch):
            if it < warmup_iters:
                cur = regular * (1 - (1 - it / warmup_iters) * (1 - warmup_ratio))
            elif it == warmup_iters:
                cur = regular
            out.append(cur)
            it += 1
    return out


def test_warmup_starts_at_warmup_ratio_and_reaches_lr_at_its_end():
    assert _lr(0) == pytest.approx(1e-3 * LR, rel=1e-12)
    assert _lr(100) == pytest.approx(LR * (1e-3 + 0.999 * 0.5), rel=1e-12)
    assert _lr(199) == pytest.approx(LR * (1e-3 + 0.999 * 199 / 200), rel=1e-12)
    assert _lr(200) == LR


def test_constant_through_epoch_7_then_cosine_per_epoch():
    ep = STEPS_PER_EPOCH
    assert all(_lr(s) == LR for s in range(200, 8 * ep, 97))  # epochs 0..7 after the warmup
    assert _lr(8 * ep - 1) == LR  # the last step of epoch 7 (0-based)
    after = MIN_LR + (LR - MIN_LR) * 0.5 * (1 + math.cos(math.pi / 11))
    assert _lr(8 * ep) == pytest.approx(after, rel=1e-12)  # the first step of epoch 8
    # one rate per epoch
    assert len({_lr(s) for s in range(12 * ep, 13 * ep)}) == 1
    per_epoch = [_lr(e * ep) for e in range(7, EPOCHS)]
    assert all(a > b for a, b in zip(per_epoch, per_epoch[1:]))


def test_last_epoch_runs_above_min_lr_and_min_lr_is_reached_after_it():
    last = MIN_LR + (LR - MIN_LR) * 0.5 * (1 + math.cos(math.pi * 10 / 11))
    assert _lr(EPOCHS * STEPS_PER_EPOCH - 1) == pytest.approx(last, rel=1e-12)
    assert last == pytest.approx(3.005e-6, rel=1e-3)
    assert _lr(EPOCHS * STEPS_PER_EPOCH) == MIN_LR and _lr(10 ** 7) == MIN_LR


def test_scheduler_matches_mmcv_by_epoch_with_a_warmup_across_epochs():
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=LR)
    sch = make_scheduler(opt, lr=LR, min_lr=MIN_LR, warmup_steps=50, total_steps=18 * 30, schedule="authors",
                         warmup_ratio=1e-3, hold_epochs=7, epoch_steps=[30] * 18)
    seen = []
    for _ in range(18 * 30):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sch.step()
    ref = _mmcv_like(LR, 1e-2, 7, 50, 1e-3, 18, 30)
    assert seen == pytest.approx(ref, rel=1e-9, abs=1e-15)


def test_uneven_epochs_use_their_own_boundaries():
    kw = dict(lr=1.0, min_lr=0.0, warmup_steps=0, warmup_ratio=1e-3, hold_epochs=1, starts=epoch_starts([3, 5, 2]))
    assert [authors_lr_at(s, **kw) for s in range(10)] == pytest.approx(
        [1.0] * 8 + [0.5 * (1 + math.cos(math.pi / 2))] * 2)


def test_paper_preset_uses_the_authors_schedule_and_cpu_the_per_step_cosine():
    paper, cpu = load_config("paper").train, load_config("cpu").train
    assert (paper.lr_schedule, paper.warmup_steps, paper.warmup_ratio, paper.hold_epochs, paper.min_lr, paper.lr,
            paper.epochs) == ("authors", 200, 1e-3, 7, 1e-6, 1e-4, 18)
    assert cpu.lr_schedule == "cosine_steps"
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=paper.lr)
    sch = scheduler_from_config(opt, paper, 18 * 1000, lambda: [1000] * 18)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-7)
    assert sch.lr_lambdas[0](8000) * paper.lr == pytest.approx(_lr(8000))


def test_cosine_steps_ignores_the_epochs_and_bad_values_name_their_key():
    tc = load_config("cpu").train
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=tc.lr)
    scheduler_from_config(opt, tc, 100, lambda: pytest.fail("cosine_steps needs no epoch plan"))
    assert opt.param_groups[0]["lr"] == pytest.approx(tc.lr / tc.warmup_steps)
    for bad, key in (({"lr_schedule": "linear"}, "train.lr_schedule"), ({"warmup_ratio": 2.0}, "train.warmup_ratio"),
                     ({"hold_epochs": -1}, "train.hold_epochs")):
        with pytest.raises(ConfigError, match=key):
            scheduler_from_config(opt, SimpleNamespace(**{**vars(tc), **bad}), 100, lambda: [10])
