"""Samples built in worker processes (``data.workers``): the same samples in the same order, a data error raised
unchanged at its turn, workers gone when the loop leaves early, and the trainer's losses unchanged."""
import os

import pytest
import torch
from fake_cache import CountingScenes, cut_after_step_2, make_scene, tiny_train_config
from fake_cache import rounded_losses as _losses
from fake_cache import two_scene_source as _source

from langocc.errors import ConfigError, DataError
from langocc.pipeline.formats.checkpoint import load_checkpoint
from langocc.pipeline.train.prefetch import planned_samples, worker_share
from langocc.pipeline.train.stream import plan_epoch
from langocc.pipeline.train.trainer import Trainer


def _scenes(n=4):
    return CountingScenes([make_scene(f"s{i}", n_keyframes=5 + i, seed=i, n_points=100) for i in range(n)])


def _build(key, window):
    return key, [f.index for f in window], os.getpid()


def test_worker_shares_interleave_back_to_the_plan():
    src = _scenes()
    plan = plan_epoch(src.lengths(), seed=0, epoch=0, batch_size=1, shuffle_buffer=4)
    for skip in (0, 5):
        shares = [worker_share(plan, skip, w, 3).samples for w in range(3)]
        merged = [s for k in range(len(shares[0])) for s in (sh[k] for sh in shares if k < len(sh))]
        assert merged == plan.samples[skip:]


@pytest.mark.parametrize("workers,skip", [(1, 0), (3, 0), (2, 7)])
def test_same_samples_in_the_same_order_built_in_worker_processes(workers, skip):
    src = _scenes()
    plan = plan_epoch(src.lengths(), seed=1, epoch=0, batch_size=1, shuffle_buffer=4)
    with planned_samples(plan, src.iter_keyframes, _build, 2, skip=skip) as plain:
        expected = list(plain)
    state = torch.get_rng_state()
    with planned_samples(plan, src.iter_keyframes, _build, 2, skip=skip, workers=workers, prefetch=3) as ahead:
        got = list(ahead)
    assert torch.equal(torch.get_rng_state(), state)  # the workers' seeds do not come from the global RNG
    assert [(k, w) for k, w, _ in got] == [(k, w) for k, w, _ in expected]
    assert [k for k, _, _ in got] == plan.samples[skip:]
    assert {pid for _, _, pid in expected} == {os.getpid()}
    assert os.getpid() not in {pid for _, _, pid in got} and len({pid for _, _, pid in got}) == workers


def test_a_data_error_in_a_worker_is_raised_unchanged_after_the_samples_before_it():
    src = _scenes()
    plan = plan_epoch(src.lengths(), seed=2, epoch=0, batch_size=1, shuffle_buffer=4)
    bad = plan.samples[6]

    def build(key, window):
        if key == bad:
            raise DataError(f"sample {key.scene_name}/{key.index}: broken camera row")
        return key

    seen = []
    with pytest.raises(DataError) as err:
        with planned_samples(plan, src.iter_keyframes, build, 1, workers=2, prefetch=2) as samples:
            for key in samples:
                seen.append(key)
    assert str(err.value) == f"sample {bad.scene_name}/{bad.index}: broken camera row"
    assert seen == plan.samples[:6]


def test_a_data_error_reading_the_cache_in_a_worker_is_raised_unchanged():
    src = _scenes()
    plan = plan_epoch(src.lengths(), seed=2, epoch=0, batch_size=1, shuffle_buffer=4)
    broken = plan.scene_order[1]

    def iter_keyframes(name):
        if name == broken:
            raise DataError(f"shards/{name}.arrow: unreadable Arrow shard (truncated)")
        yield from src.iter_keyframes(name)

    with pytest.raises(DataError) as err:
        with planned_samples(plan, iter_keyframes, _build, 1, workers=2, prefetch=2) as samples:
            list(samples)
    assert str(err.value) == f"shards/{broken}.arrow: unreadable Arrow shard (truncated)"


def test_leaving_early_shuts_the_workers_down():
    src = _scenes()
    plan = plan_epoch(src.lengths(), seed=3, epoch=0, batch_size=1, shuffle_buffer=4)
    with planned_samples(plan, src.iter_keyframes, _build, 1, workers=2, prefetch=2) as samples:
        first = [next(samples) for _ in range(3)]
        pids = {pid for _, _, pid in first}
    assert [k for k, _, _ in first] == plan.samples[:3]
    for pid in pids:  # the workers have exited (and been reaped)
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)


def _cfg(**data):
    return tiny_train_config({"num_threads": 1}, data, {"lidar_carving_weight": 1.0})


def test_trainer_losses_are_the_same_with_workers_and_after_a_resume_with_other_workers(tmp_path):
    plain = Trainer(_cfg(), _source(), tmp_path / "plain").fit()
    ahead = Trainer(_cfg(workers=2, prefetch=2), _source(), tmp_path / "ahead").fit()
    assert _losses(ahead.history) == _losses(plain.history) and len(plain.history) == 4
    a = load_checkpoint(tmp_path / "plain" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "ahead" / "checkpoint.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    run = tmp_path / "cut"  # a run cut after step 2 resumes with another number of workers
    cut_after_step_2(tmp_path / "plain", run)
    resumed = Trainer(_cfg(workers=1), _source(), run, resume=True).fit()
    assert _losses(resumed.history) == _losses(plain.history)


def test_bad_workers_or_prefetch_is_a_config_error(tmp_path):
    for bad, key in (({"workers": -1}, "data.workers"), ({"workers": 1, "prefetch": 0}, "data.prefetch")):
        with pytest.raises(ConfigError, match=key):
            Trainer(_cfg(**bad), _source(), tmp_path / "bad")
