"""``langocc train`` on the real tiny cache: outputs, resolved config, --resume, --set, bad input."""
import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from langocc.cli.main import cli
from langocc.cli.train import parse_overrides
from langocc.errors import ConfigError
from langocc.pipeline.formats.checkpoint import load_checkpoint


def _train(*args):
    return CliRunner().invoke(cli, ["train", *args], catch_exceptions=False)


def test_fixture_run_has_everything_evaluation_needs(tiny_run_dir, tiny_cache_dir):
    run = Path(tiny_run_dir)
    for name in ("checkpoint.pt", "metrics.jsonl", "loss.png", "config.yaml", "checkpoints/last.pt"):
        assert (run / name).is_file(), name
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["step"] == 3
    assert state["cache"]["teacher_id"].startswith("oracle")
    assert state["config"]["model"]["feature_dim"] == state["cache"]["feature_dim"]
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    from langocc.config import load_config

    assert load_config(str(run / "config.yaml")).model.feature_dim == state["cache"]["feature_dim"]


def test_cli_train_resume_and_overrides(tiny_cache_dir, tmp_path):
    out = tmp_path / "run"
    common = ["--cache", tiny_cache_dir, "--out", str(out), "--set", "train.num_threads=1",
              "--set", "train.checkpoint_every=1", "--set", "data.rays_per_sample=64"]
    r = _train("--config", "tiny", "--set", "train.max_steps=2", *common)
    assert r.exit_code == 0, r.output
    assert "2 steps" in r.output
    # resume without --config: RUN_DIR/config.yaml is used; a longer max_steps is allowed
    r = _train("--resume", "--set", "train.max_steps=3", *common)
    assert r.exit_code == 0, r.output
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 3


def test_cli_train_refuses_a_folder_holding_a_run_unless_told_resume_or_overwrite(tiny_cache_dir, tmp_path):
    out = tmp_path / "run"
    common = ["--config", "tiny", "--cache", tiny_cache_dir, "--out", str(out), "--set", "train.num_threads=1",
              "--set", "data.rays_per_sample=64"]
    assert _train("--set", "train.max_steps=2", *common).exit_code == 0
    first = load_checkpoint(out / "checkpoint.pt")
    (out / "notes.txt").write_text("mine")
    r = _train("--set", "train.max_steps=1", *common)
    assert r.exit_code == 2 and str(out) in r.output and "--resume" in r.output and "--overwrite" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert load_checkpoint(out / "checkpoint.pt")["step"] == first["step"] == 2  # nothing lost
    r = _train("--resume", "--overwrite", *common)
    assert r.exit_code == 2 and "pass one" in r.output
    r = _train("--overwrite", "--set", "train.max_steps=1", *common)
    assert r.exit_code == 0, r.output
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 1
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step_0000001.pt"]
    assert len((out / "metrics.jsonl").read_text().splitlines()) <= 1
    assert (out / "notes.txt").read_text() == "mine"  # only the run's own files are replaced


def test_cli_bad_input_is_one_line_and_exit_2(tiny_cache_dir, tmp_path):
    r = CliRunner().invoke(cli, ["train", "--cache", tiny_cache_dir, "--config", "tiny", "--out", str(tmp_path / "a"),
                                 "--set", "train.lrr=1"])
    assert r.exit_code == 2 and "unknown key 'lrr'" in r.output
    r = CliRunner().invoke(cli, ["train", "--cache", str(tmp_path / "nope"), "--config", "tiny",
                                 "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "manifest.json" in r.output
    r = CliRunner().invoke(cli, ["train", "--cache", tiny_cache_dir, "--config", "tiny", "--out", str(tmp_path / "c"),
                                 "--set", "data.split=nosuchsplit"])
    assert r.exit_code == 2 and "no scenes of split 'nosuchsplit'" in r.output


def test_reducer_mismatch_and_on_the_fly_reduction(tiny_cache_dir, tmp_path):
    import numpy as np

    from langocc.config import load_config
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.train.run import train_from_cache
    from langocc.reducer import Reducer

    meta = FeatureCache(tiny_cache_dir).meta
    U = np.linalg.qr(np.random.default_rng(0).normal(size=(meta.feature_dim, 16)))[0].astype(np.float32)
    good = Reducer(U=U, teacher_id=meta.teacher_id, vocabulary_hash="x").save(tmp_path / "good.pt")
    bad_L = Reducer(U=U[:-1], teacher_id=meta.teacher_id, vocabulary_hash="x").save(tmp_path / "badL.pt")
    cfg = load_config("tiny", {"train": {"max_steps": 1, "num_threads": 1},
                               "data": {"rays_per_sample": 32, "rays_per_sample_reduced": 48}})
    with pytest.raises(ConfigError, match="L="):
        train_from_cache(cfg, Path(tiny_cache_dir), tmp_path / "r1", reducer_path=bad_L)
    res = train_from_cache(cfg, Path(tiny_cache_dir), tmp_path / "r2", reducer_path=good)
    state = load_checkpoint(res.checkpoint)
    assert state["config"]["model"]["feature_dim"] == 16
    assert state["config"]["data"]["rays_per_sample"] == 48  # the Reduced model's ray count (authors: 14336)
    assert state["reducer"]["reducer_id"] == Reducer.load(good).reducer_id
    assert torch.equal(state["reducer"]["U"], torch.from_numpy(U))


def test_parse_overrides():
    assert parse_overrides(("train.lr=1e-3", "grid.shape=[8, 8, 4]", "train.max_steps=null")) == {
        "train": {"lr": 1e-3, "max_steps": None}, "grid": {"shape": [8, 8, 4]}}
    with pytest.raises(ConfigError):
        parse_overrides(("novalue",))


def test_cli_train_with_worker_processes_matches_the_loop(tiny_cache_dir, tmp_path):
    """Forked workers read the real Arrow cache through their own memory maps: the same losses as the loop."""
    losses = {}
    for w in (0, 2):
        r = _train("--cache", tiny_cache_dir, "--config", "tiny", "--out", str(tmp_path / f"w{w}"),
                   "--set", "train.num_threads=1", "--set", "train.max_steps=2", "--set", "data.rays_per_sample=64",
                   "--set", f"data.workers={w}")
        assert r.exit_code == 0, r.output
        losses[w] = [json.loads(x)["loss"] for x in (tmp_path / f"w{w}" / "metrics.jsonl").read_text().splitlines()]
    assert losses[2] == losses[0] and len(losses[0]) == 2
