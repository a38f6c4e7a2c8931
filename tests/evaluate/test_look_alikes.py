"""``benchmarks/retrieval_ceiling.py --look-alikes``: positives tie with the instances that look the same."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from langocc.metrics.retrieval import average_precision

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def ceiling():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("retrieval_ceiling", BENCH / "retrieval_ceiling.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.path.remove(str(BENCH))


def test_positives_tie_with_their_look_alikes(ceiling):
    looks = {1: ("car", "red"), 2: ("car", "red"), 3: ("car", "blue"), 4: ("building", None), 5: ("building", None)}
    ids = np.array([0, 1, 1, 1, 2, 3, 3, 4, 5, 5, 9])  # 9: not in the table (scores 0)
    labels = (ids == 1).astype(np.uint8)  # "a red hatchback" = instance 1; instance 2 is a red coupe
    score = ceiling.look_alike_score(labels, ids, looks)
    assert score.tolist() == [0, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]
    assert average_precision(labels, score) == pytest.approx(3 / 4)  # the positives' share of the tied set
    building = ceiling.look_alike_score((ids == 5).astype(np.uint8), ids, looks)
    assert average_precision(ids == 5, building) == pytest.approx(2 / 3)
    blue = ceiling.look_alike_score((ids == 3).astype(np.uint8), ids, looks)
    assert average_precision(ids == 3, blue) == 1.0  # no look-alike: a perfect recogniser ranks it first


def test_needs_colour_records(ceiling):
    class Info:
        scene_name = "scene-0001"
        instances = [{"id": 1, "kind": "car", "description": "a red coupe"}]  # a synthetic_instances.v1 record

    with pytest.raises(SystemExit, match="synthetic_instances.v2"):
        ceiling.look_table(Info())
