"""Training in the usual tooling: TensorBoard event files (scalars and the rendered-vs-teacher picture), no
progress bar without a terminal, the distributed helpers (mean over ranks, SyncBN, scenes per rank), the train
command's flags, and a ``langocc`` start-up that does not load torch."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from langocc.cli.main import cli
from langocc.errors import ConfigError
from langocc.pipeline.train.distributed import DistInfo, check_scenes_for_ranks, mean_over_ranks, sync_batch_norm
from langocc.pipeline.train.metrics_log import RenderPreview, pca_to_rgb, scalar_tag
from langocc.pipeline.train.trainer import Trainer
from train.fake_cache import tiny_train_config, two_scene_source


def _events(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    return acc


def test_tensorboard_gets_losses_lr_throughput_and_a_picture_every_n_records(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny_train_config({"tensorboard_image_every": 2}), two_scene_source(), run).fit()
    acc = _events(run)
    tags = set(acc.Tags()["scalars"])
    assert {"loss/loss", "optim/lr", "optim/grad_norm", "throughput/samples_per_s", "throughput/rays_per_s",
            "train/opacity"} <= tags
    assert [e.step for e in acc.Scalars("loss/loss")] == [1, 2, 3, 4]
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [e.value for e in acc.Scalars("loss/loss")] == pytest.approx([r["loss"] for r in records], rel=1e-6)
    assert all(r["samples_per_s"] > 0 for r in records)
    images = acc.Images("render/teacher_vs_rendered")
    assert [e.step for e in images] == [2, 4]  # every 2nd record
    assert images[0].width > 3 * images[0].height


def test_no_tensorboard_writes_no_event_files_and_the_same_losses(tmp_path):
    a = Trainer(tiny_train_config({"tensorboard": False}), two_scene_source(), tmp_path / "a").fit()
    b = Trainer(tiny_train_config({"tensorboard_image_every": 1}), two_scene_source(), tmp_path / "b").fit()
    assert not (tmp_path / "a" / "tensorboard").exists() and (tmp_path / "b" / "tensorboard").is_dir()
    # the picture runs the model in eval mode without gradients or random numbers: training is unchanged
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]


def test_render_preview_is_image_teacher_and_rendered_side_by_side(tmp_path):
    cfg = tiny_train_config()
    src = two_scene_source()
    tr = Trainer(cfg, src, tmp_path / "run")
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    img = RenderPreview(cfg, src, "s0", height=40)(tr.model, tr.device)
    assert img.dtype == np.uint8 and img.shape[0] == 40 and img.shape[2] == 3
    assert img.shape[1] == 3 * round(40 * 112 / 64) + 8
    assert tr.model.training and all(torch.equal(before[k], v) for k, v in tr.model.state_dict().items())
    rgb = RenderPreview(tiny_train_config(), src, "s0", camera="no-such-camera")(tr.model, tr.device)
    assert rgb is not None  # falls back to the first camera


def test_pca_to_rgb_gives_equal_features_equal_colours():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(6, 7, 16))
    same, other = pca_to_rgb(ref, ref.copy())
    assert same.shape == (6, 7, 3) and 0 <= same.min() and same.max() <= 1
    np.testing.assert_allclose(same, other)
    assert scalar_tag("loss") == "loss/loss" and scalar_tag("opacity") == "train/opacity"


def test_progress_bar_only_on_a_terminal(tmp_path, capfd, caplog):
    caplog.set_level("INFO", logger="langocc.pipeline.train.trainer")
    Trainer(tiny_train_config({"tensorboard": False}), two_scene_source(), tmp_path / "run", progress=True).fit()
    err = capfd.readouterr().err
    assert "step/s" not in err and "s/step" not in err and "\r" not in err
    assert any("step 4/4 loss" in r.getMessage() for r in caplog.records)  # a log line per record instead


def _mean_worker(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        mean = mean_over_ranks({"loss": 1.0 + 2 * rank, "opacity": 0.25 * rank}, DistInfo(rank, 2, 0))
        with open(f"{out}.{rank}", "w") as f:
            json.dump(mean, f)
    finally:
        dist.destroy_process_group()


def test_logged_values_are_means_over_the_ranks(tmp_path):
    import torch.multiprocessing as mp

    out = str(tmp_path / "mean")
    mp.start_processes(_mean_worker, args=(f"file://{tmp_path / 'init'}", out), nprocs=2, start_method="fork")
    for rank in (0, 1):
        assert json.loads(open(f"{out}.{rank}").read()) == {"loss": 2.0, "opacity": 0.125}
    assert mean_over_ranks({"loss": 3.0}, DistInfo()) == {"loss": 3.0}


def test_sync_bn_converts_batch_norm_only_when_asked_under_several_processes():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4))
    weight = net[1].weight
    two = DistInfo(rank=0, world_size=2)
    assert sync_batch_norm(net, DistInfo(), torch.device("cuda"), True) is net  # one process: unchanged
    assert sync_batch_norm(net, two, torch.device("cuda"), False) is net
    synced = sync_batch_norm(net, two, torch.device("cuda"), True)  # converting needs no GPU
    assert isinstance(synced[1], torch.nn.SyncBatchNorm) and synced[1].weight is weight
    with pytest.raises(ConfigError, match="train.sync_bn"):
        sync_batch_norm(net, two, torch.device("cpu"), True)


def test_fewer_scenes_than_processes_is_one_line():
    check_scenes_for_ranks(2, DistInfo(rank=0, world_size=2), "train")
    with pytest.raises(ConfigError) as info:
        check_scenes_for_ranks(1, DistInfo(rank=1, world_size=4), "train")
    assert "1 training scene(s)" in str(info.value) and "4 processes" in str(info.value)
    assert "\n" not in str(info.value)


def test_train_flags_set_config_fields(tiny_cache_dir, tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", "--cache", tiny_cache_dir, "--config", "tiny", "--out", str(run),
                                 "--set", "train.max_steps=1", "--set", "train.num_threads=1",
                                 "--set", "data.rays_per_sample=64", "--device", "cpu", "--seed", "7",
                                 "--workers", "0", "--no-tensorboard"])
    assert r.exit_code == 0, r.output
    from langocc.config import load_config

    cfg = load_config(str(run / "config.yaml"))
    assert (cfg.train.device, cfg.train.seed, cfg.data.workers, cfg.train.tensorboard) == ("cpu", 7, 0, False)
    assert not (run / "tensorboard").exists()


def test_the_picture_of_a_real_cache_run_in_the_reduced_space(tiny_cache_dir, tmp_path):
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.reducer import Reducer

    meta = FeatureCache(tiny_cache_dir).meta
    U = np.linalg.qr(np.random.default_rng(0).normal(size=(meta.feature_dim, 16)))[0].astype(np.float32)
    reducer = Reducer(U=U, teacher_id=meta.teacher_id, vocabulary_hash="x").save(tmp_path / "R.pt")
    run = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", "--cache", tiny_cache_dir, "--config", "tiny", "--out", str(run),
                                 "--reducer", str(reducer), "--set", "train.max_steps=1",
                                 "--set", "train.num_threads=1", "--set", "data.rays_per_sample=64",
                                 "--set", "train.tensorboard_image_every=1"])
    assert r.exit_code == 0, r.output
    (image,) = _events(run).Images("render/teacher_vs_rendered")
    assert image.step == 1 and image.height == 128


def test_synth_takes_the_table_folder_as_version(monkeypatch, tmp_path):
    import langocc.pipeline.synth as synth

    seen = []

    def fake(cfg, out, progress):
        seen.append(cfg.version)
        raise SystemExit(0)

    monkeypatch.setattr(synth, "generate_dataroot", fake)
    runner = CliRunner()
    assert runner.invoke(cli, ["synth", "--out", str(tmp_path / "w"), "--version", "v1.0-mine"]).exit_code == 0
    assert runner.invoke(cli, ["synth", "--out", str(tmp_path / "w"), "--version-name", "old"]).exit_code == 0
    assert seen == ["v1.0-mine", "v1.0-old"]
    r = runner.invoke(cli, ["synth", "--out", str(tmp_path / "w"), "--version", "mine"])
    assert r.exit_code == 2 and "v1.0-<name>" in r.output
    assert "--version-name" not in runner.invoke(cli, ["synth", "--help"]).output


def test_importing_the_cli_does_not_import_torch():
    code = ("import sys, langocc.cli.main; "
            "print(sorted(m for m in ('torch', 'tensorboard', 'sklearn', 'scipy', 'pyarrow') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_evaluate_default_taus_are_the_pipeline_defaults():
    from langocc.cli.evaluate import DEFAULT_TAUS
    from langocc.pipeline.evaluate import DEFAULT_TAUS as PIPELINE_TAUS

    assert tuple(float(t) for t in DEFAULT_TAUS.split(",")) == PIPELINE_TAUS
