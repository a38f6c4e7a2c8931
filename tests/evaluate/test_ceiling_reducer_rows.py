"""``benchmarks/retrieval_ceiling.py --reducer``: the teacher projection through a reducer, scored in its space."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures.benchmarks import benchmark_module

from langocc.pipeline.feature_cache import FeatureCache
from langocc.reducer import Reducer


def _run(mod, monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", ["retrieval_ceiling.py", *map(str, args)])
    mod.main()


def test_reducer_rows_score_the_teacher_in_the_reduced_space(tiny_dataroot, tiny_mcap_dir, tiny_cache_dir, tmp_path,
                                                             monkeypatch):
    meta = FeatureCache(tiny_cache_dir).meta
    L = meta.feature_dim
    # an orthonormal full-rank U keeps every cosine, so its row must equal the teacher projection's;
    # a 2-d U keeps two directions of 384 and must lose retrieval
    Q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((L, L)))
    Reducer(U=Q.astype(np.float32), teacher_id=meta.teacher_id, vocabulary_hash="").save(tmp_path / "full.pt")
    Reducer(U=Q[:, :2].astype(np.float32), teacher_id=meta.teacher_id, vocabulary_hash="").save(tmp_path / "two.pt")
    common = ["--cache", tiny_cache_dir, "--mcap", tiny_mcap_dir, "--retrieval", Path(tiny_dataroot) / "retrieval",
              "--split", "train", "--grid", "tiny"]  # val holds one query, without positives
    with benchmark_module("retrieval_ceiling") as mod:
        _run(mod, monkeypatch, *common, "--reducer", tmp_path / "full.pt", "--reducer", tmp_path / "two.pt",
             "--json", tmp_path / "rows.json")
        rows = json.loads((tmp_path / "rows.json").read_text())
        full = rows["teacher projection through the L'=384 reducer full.pt"]
        two = rows["teacher projection through the L'=2 reducer two.pt"]
        base = rows["teacher projection"]
        assert full["map_visible"] == pytest.approx(base["map_visible"], abs=1e-6)
        assert [q["ap_visible"] for q in full["per_query"]] == pytest.approx([q["ap_visible"] for q in base["per_query"]],
                                                                         abs=1e-6, nan_ok=True)
        assert two["map_visible"] < base["map_visible"] - 0.05
        train = {s.scene_name for s in FeatureCache(tiny_cache_dir).scenes() if s.split == "train"}
        assert {q["scene"] for q in base["per_query"]} <= train and all(q["scene"] for q in base["per_query"])
        Reducer(U=Q[:, :4].astype(np.float32), teacher_id="another:teacher", vocabulary_hash="").save(tmp_path / "x.pt")
        with pytest.raises(SystemExit, match=r"--reducer .*x\.pt: .*another:teacher"):
            _run(mod, monkeypatch, *common, "--reducer", tmp_path / "x.pt")


def test_lifted_rows_split_a_lifted_models_features_into_its_2d_head_and_its_3d_residual(
        tiny_dataroot, tiny_mcap_dir, tiny_cache_dir, tmp_path, monkeypatch):
    """With the 2D head's map zeroed the read at the points is the 3D residual alone (the same APs); the rows of a
    voxels-readout model are read at the points all the same."""
    import torch

    from langocc.cli.train import parse_overrides
    from langocc.config import config_to_dict, load_config
    from langocc.model import LangOccNet
    from langocc.pipeline.train.checkpoint import CHECKPOINT_FORMAT, atomic_torch_save

    meta = FeatureCache(tiny_cache_dir).meta
    cfg = load_config("tiny", parse_overrides(("model.encoder=voxel_sampling", "model.image_head=true",
                                               "model.lifted_image_head=true", f"model.feature_dim={meta.feature_dim}")))
    torch.manual_seed(0)
    net = LangOccNet(cfg)
    with torch.no_grad():
        net.image_head.weight.zero_()
        net.image_head.bias.zero_()
    ckpt = tmp_path / "lifted.pt"
    atomic_torch_save({"step": 0, "config": config_to_dict(cfg), "model": net.state_dict(),
                       "format": CHECKPOINT_FORMAT}, ckpt)
    with benchmark_module("retrieval_ceiling") as mod:
        _run(mod, monkeypatch, "--cache", tiny_cache_dir, "--mcap", tiny_mcap_dir, "--retrieval",
             Path(tiny_dataroot) / "retrieval", "--split", "train", "--grid", "tiny", "--checkpoint", ckpt,
             "--json", tmp_path / "rows.json")
        rows = json.loads((tmp_path / "rows.json").read_text())
        whole, alone, residual = (rows[n] for n in mod.LIFTED_ROWS)
        assert whole["n_queries"] > 0
        assert [q["ap_visible"] for q in whole["per_query"]] == pytest.approx(
            [q["ap_visible"] for q in residual["per_query"]], abs=1e-6, nan_ok=True)
        assert len(alone["per_query"]) == len(whole["per_query"])
