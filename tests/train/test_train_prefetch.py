"""Samples built on background threads (``data.workers``): the same samples in the same order, errors at their
turn, prompt stop when the loop leaves early, and the trainer's losses unchanged."""
import itertools
import shutil
import threading
import time

import pytest
from fake_cache import CountingScenes, make_scene

from langocc.config import load_config
from langocc.errors import ConfigError, DataError
from langocc.pipeline.train.prefetch import built_ahead
from langocc.pipeline.train.trainer import Trainer


def _stream(n):
    """A stream like stream_samples: calls build once per item and yields its result (in a shuffled order)."""
    def stream(build):
        held = {}
        for i in range(n):
            held[i] = build(i)
            if i % 3 == 2:  # release in a different order than built, as the shuffle buffer does
                for k in sorted(held, reverse=True):
                    yield held.pop(k)
        for k in sorted(held):
            yield held.pop(k)
    return stream


def _build(i):
    time.sleep(0.002 * (i % 4))  # builds finish out of submission order
    return (i, threading.current_thread().name)


@pytest.mark.parametrize("workers", [1, 3])
def test_same_items_in_the_same_order_built_on_worker_threads(workers):
    with built_ahead(_stream(20), _build, workers=0, ahead=4) as plain:
        expected = [i for i, _ in plain]
    with built_ahead(_stream(20), _build, workers=workers, ahead=4) as ahead:
        got = list(ahead)
    assert [i for i, _ in got] == expected and sorted(expected) == list(range(20))
    assert all(name.startswith("langocc-build") for _, name in got)


def test_a_failing_build_raises_at_its_turn_after_the_items_before_it():
    def build(i):
        if i == 5:
            raise DataError("sample 5: broken")
        return i

    seen = []
    with pytest.raises(DataError, match="sample 5"):
        with built_ahead(_stream(12), build, workers=2, ahead=3) as items:
            for i in items:
                seen.append(i)
    with built_ahead(_stream(12), lambda i: i, workers=0, ahead=3) as plain:
        order = list(plain)
    assert seen == order[:order.index(5)]


def test_a_failing_stream_is_raised_in_the_loop():
    def stream(build):
        yield build(0)
        raise DataError("cache shard s1.arrow: truncated")

    with pytest.raises(DataError, match="s1.arrow"):
        with built_ahead(stream, lambda i: i, workers=2, ahead=2) as items:
            assert next(items) == 0
            next(items)


def test_leaving_early_stops_an_endless_stream_and_its_threads():
    built = itertools.count()

    def stream(build):
        for i in itertools.count():
            yield build(i)

    def build(i):
        next(built)
        return i

    before = set(threading.enumerate())
    with built_ahead(stream, build, workers=2, ahead=4) as items:
        assert [next(items) for _ in range(3)] == [0, 1, 2]
    assert set(threading.enumerate()) <= before  # producer and pool joined
    assert next(built) <= 3 + 4 + 2 + 1  # taken + queued + running (+ one submitted while the queue was full)


def test_ahead_must_be_positive():
    with pytest.raises(ValueError, match="ahead"):
        with built_ahead(_stream(3), _build, workers=1, ahead=0):
            pass


def _cfg(**data):
    over = {"model": {"feature_dim": 8}, "loss": {"lidar_carving_weight": 1.0},
            "data": {"rays_per_sample": 128, **data},
            "train": {"max_steps": 4, "checkpoint_every": 2, "log_every": 1}}
    return load_config("tiny", over)


def _source():
    return CountingScenes([make_scene(f"s{i}", n_keyframes=3, seed=i, image_hw=(64, 112), n_points=800)
                           for i in range(2)])


def _losses(history):
    return [round(h["loss"], 6) for h in history]


def test_trainer_losses_are_the_same_with_workers_and_resume_may_change_them(tmp_path):
    plain = Trainer(_cfg(), _source(), tmp_path / "plain").fit()
    ahead = Trainer(_cfg(workers=2, prefetch=2), _source(), tmp_path / "ahead").fit()
    assert _losses(ahead.history) == _losses(plain.history) and len(plain.history) == 4
    run = tmp_path / "cut"  # a run cut after step 2 resumes with other workers
    shutil.copytree(tmp_path / "plain", run)
    ck = run / "checkpoints"
    (ck / "step_0000004.pt").unlink()
    shutil.copy(ck / "step_0000002.pt", ck / "last.pt")
    (run / "checkpoint.pt").unlink()
    resumed = Trainer(_cfg(workers=1), _source(), run, resume=True).fit()
    assert _losses(resumed.history) == _losses(plain.history)


def test_negative_workers_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="data.workers"):
        Trainer(_cfg(workers=-1), _source(), tmp_path / "bad")
