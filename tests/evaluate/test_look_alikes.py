"""``benchmarks/retrieval_ceiling.py --look-alikes``: positives tie with the instances that look the same."""
import numpy as np
import pytest
from fixtures.benchmarks import benchmark_module

from langocc.metrics.retrieval import average_precision


@pytest.fixture(scope="module")
def ceiling():
    with benchmark_module("retrieval_ceiling") as mod:
        yield mod


class Entry:
    token, query, split = "tok", "a red hatchback", "val"


def test_look_alikes_rank_first_in_random_order(ceiling):
    looks = {1: ("car", "red"), 2: ("car", "red"), 3: ("car", "blue"), 4: ("building", None), 5: ("building", None)}
    ids = np.array([0, 1, 1, 1, 2, 3, 3, 4, 5, 5, 9])  # 9: not in the table (scores 0)
    labels = (ids == 1).astype(np.uint8)  # "a red hatchback" = instance 1; instance 2 is a red coupe
    rng = np.random.default_rng(0)
    aps, firsts = [], set()
    for _ in range(400):
        score = ceiling.look_alike_score(labels, ids, looks, rng)
        assert (score[(ids == 1) | (ids == 2)] >= 1).all() and (score[(ids != 1) & (ids != 2)] == 0).all()
        assert len(set(score[ids == 1])) == 1  # one score per instance
        firsts.add(int(ids[score.argmax()]))
        aps.append(average_precision(labels, score))
    assert firsts == {1, 2}  # either look-alike may come first
    # instance 1 first: AP 1; instance 2 first: its 3 points tie, so precision 3/4 at recall 1; each half the time
    assert np.mean(aps) == pytest.approx((1 + 3 / 4) / 2, abs=0.03)
    tied, shuffled = ceiling.look_alike_ap(labels, ids, looks, np.ones(len(ids), bool), None, Entry())
    assert tied.ap == pytest.approx(3 / 4)  # the positives' share of the tied points
    assert shuffled.ap == pytest.approx((1 + 3 / 4) / 2, abs=0.1) and shuffled.ap > tied.ap
    blue = ceiling.look_alike_score((ids == 3).astype(np.uint8), ids, looks, rng)
    assert average_precision(ids == 3, blue) == 1.0  # no look-alike: a perfect recogniser ranks it first


def test_needs_colour_records(ceiling):
    class Info:
        scene_name = "scene-0001"
        instances = [{"id": 1, "kind": "car", "description": "a red coupe"}]  # a synthetic_instances.v1 record

    with pytest.raises(SystemExit, match="synthetic_instances.v2"):
        ceiling.look_table(Info())
