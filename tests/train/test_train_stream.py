"""Streaming: plan determinism, shuffle-buffer bounds, the temporal window reads each keyframe once, DDP shards."""
import numpy as np
import pytest
from langocc.errors import DataError
from fake_cache import CountingScenes, make_scene

from langocc.pipeline.train.stream import (
    SceneLength,
    plan_epoch,
    shuffle_buffer_order,
    stream_samples,
    temporal_windows,
)


def test_temporal_windows_clamp_and_order():
    got = [(t, "".join(w)) for t, w in temporal_windows(iter("abcd"), 1)]
    assert got == [(0, "aab"), (1, "abc"), (2, "bcd"), (3, "cdd")]
    got = [(t, "".join(w)) for t, w in temporal_windows(iter("abc"), 2)]
    assert got == [(0, "aaabc"), (1, "aabcc"), (2, "abccc")]
    assert [w for _, w in temporal_windows(iter("ab"), 0)] == [["a"], ["b"]]
    assert list(temporal_windows(iter(""), 3)) == []


def test_temporal_windows_reads_each_keyframe_once_and_holds_at_most_2h_plus_1():
    pulled, alive = [], []

    def source():
        for i in range(30):
            pulled.append(i)
            yield i

    H = 4
    for t, w in temporal_windows(source(), H):
        assert w == [min(max(t + o, 0), 29) for o in range(-H, H + 1)]
        alive.append(len(pulled) - max(0, t - H))  # pulled but not yet droppable
    assert pulled == list(range(30))
    assert max(alive) <= 2 * H + 1


def test_shuffle_buffer_order_is_a_bounded_permutation():
    rng = np.random.default_rng(0)
    items = list(range(100))
    out = shuffle_buffer_order(items, 8, rng)
    assert sorted(out) == items
    assert out != items
    for pos, item in enumerate(out):  # nothing leaves before it arrived, nothing waits beyond the buffer
        assert item <= pos + 8 - 1 + 1
    assert shuffle_buffer_order(items, 1, rng) == items


def test_plan_is_deterministic_and_changes_with_epoch():
    scenes = [SceneLength(f"s{i}", 7 + i) for i in range(5)]
    a = plan_epoch(scenes, seed=3, epoch=0, batch_size=2, shuffle_buffer=6)
    b = plan_epoch(scenes, seed=3, epoch=0, batch_size=2, shuffle_buffer=6)
    c = plan_epoch(scenes, seed=3, epoch=1, batch_size=2, shuffle_buffer=6)
    assert a.samples == b.samples and a.scene_order == b.scene_order
    assert a.samples != c.samples
    assert a.n_steps == sum(7 + i for i in range(5)) // 2
    assert len(set(a.samples)) == len(a.samples)
    # samples of different scenes are mixed within the shuffle window
    first = {k.scene_name for k in a.samples[:10]}
    assert len(first) >= 2


def test_ddp_plans_split_scenes_and_agree_on_steps():
    scenes = [SceneLength(f"s{i}", 5 + 2 * i) for i in range(5)]
    plans = [plan_epoch(scenes, seed=0, epoch=2, batch_size=3, shuffle_buffer=4, rank=r, world_size=2)
             for r in range(2)]
    assert plans[0].n_steps == plans[1].n_steps
    assert not set(plans[0].scene_order) & set(plans[1].scene_order)
    assert set(plans[0].scene_order) | set(plans[1].scene_order) == {s.scene_name for s in scenes}
    for p in plans:
        assert len(p.samples) == p.n_steps * 3
        assert {k.scene_name for k in p.samples} <= set(p.scene_order)


def test_stream_reads_each_camera_row_once_per_epoch_and_bounds_memory():
    src = CountingScenes([make_scene(f"s{i}", n_keyframes=6 + i, seed=i, n_points=200) for i in range(4)])
    plan = plan_epoch(src.lengths(), seed=0, epoch=0, batch_size=1, shuffle_buffer=5)
    sizes = []
    out = list(stream_samples(plan, src.iter_keyframes, lambda k, w: (k, [f.index for f in w]), horizon=3,
                              on_buffer_size=sizes.append))
    assert [k for k, _ in out] == plan.samples
    assert set(src.reads.values()) == {1}
    assert len(src.reads) == sum(6 + i for i in range(4))
    assert max(sizes) <= 5
    for key, window in out:
        n = src.scenes[key.scene_name].n_keyframes
        assert window == [min(max(key.index + o, 0), n - 1) for o in range(-3, 4)]


def test_stream_skip_continues_the_same_order_without_building_skipped_samples():
    src = CountingScenes([make_scene(f"s{i}", n_keyframes=5, seed=i, n_points=100) for i in range(3)])
    plan = plan_epoch(src.lengths(), seed=1, epoch=0, batch_size=1, shuffle_buffer=3)
    built = []
    build = lambda k, w: built.append(k) or k  # noqa: E731
    tail = list(stream_samples(plan, src.iter_keyframes, build, horizon=1, skip=9))
    assert tail == plan.samples[9:]
    assert set(built) == set(plan.samples[9:])


def test_stream_raises_when_a_scene_is_shorter_than_planned():
    src = CountingScenes([make_scene("s0", n_keyframes=4, n_points=50)])
    plan = plan_epoch([SceneLength("s0", 6)], seed=0, epoch=0, batch_size=1, shuffle_buffer=1)
    with pytest.raises(DataError, match="before planned sample"):
        list(stream_samples(plan, src.iter_keyframes, lambda k, w: k, horizon=0))
