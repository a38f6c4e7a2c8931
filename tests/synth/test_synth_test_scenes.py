"""``langocc synth --test-scenes``: the last scenes form a test split, in splits.json and in the retrieval CSVs."""
import json

import pytest

from langocc.pipeline.synth import SynthConfig, generate_dataroot
from langocc.pipeline.synth.retrieval_benchmark import assign_splits


def test_scene_splits_are_train_then_val_then_test():
    cfg = SynthConfig(scenes=6, val_scenes=2, test_scenes=1)
    cfg.validate()
    assert cfg.scene_splits() == ["train", "train", "train", "val", "val", "test"]
    assert SynthConfig(scenes=6).scene_splits() == ["train"] * 4 + ["val"] * 2


def test_a_world_without_test_scenes_keeps_its_identity():
    assert "test_scenes" not in SynthConfig(scenes=6).identity()
    assert SynthConfig(scenes=6, test_scenes=1).identity()["test_scenes"] == 1


@pytest.mark.parametrize("kw", [{"test_scenes": -1}, {"val_scenes": 3, "test_scenes": 3}, {"scenes": 1, "test_scenes": 1}])
def test_test_scenes_that_leave_no_training_scene_are_refused(kw):
    with pytest.raises(ValueError, match="test-scenes"):
        SynthConfig(**{"scenes": 6, **kw}).validate()


def test_retrieval_samples_take_their_scenes_split_when_there_are_test_scenes():
    def rows(splits):
        return [{"token": str(i), "scene_split": s, "ann_path": "a", "pts_path": "p", "query": "q"}
                for i, s in enumerate(splits)]
    with_test = assign_splits(rows(["train", "val", "val", "test", "test"]))
    assert [r["split"] for r in with_test] == ["train", "val", "val", "test", "test"]
    without = assign_splits(rows(["train", "val", "val", "val"]))
    assert [r["split"] for r in without] == ["train", "val", "test", "val"]


def test_a_world_with_a_test_scene_writes_the_test_split(tmp_path):
    summary = generate_dataroot(SynthConfig(scenes=3, frames=2, val_scenes=1, test_scenes=1, image_scale=0.05,
                                            workers=1), tmp_path / "w")
    splits = json.loads((tmp_path / "w" / "splits.json").read_text())
    assert splits == {"train": ["synth-0001"], "val": ["synth-0002"], "test": ["synth-0003"]}
    assert summary.test_scenes == ["synth-0003"]
    rows = [ln.split(";") for ln in (tmp_path / "w" / "retrieval" / "retrieval_anns_test.csv").read_text().splitlines()]
    assert rows and {r[1] for r in rows} == {"test"}
    ann = json.loads((tmp_path / "w" / "annotations.json").read_text())
    assert ann["test_split"] == ["synth-0003"]
