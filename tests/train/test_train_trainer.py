"""The trainer on small in-memory scenes: deterministic, exact resume, NaN stops with the last good checkpoint."""
import json

import pytest
import torch
from fake_cache import cut_after_step_2, tiny_train_config
from fake_cache import rounded_losses as _losses
from fake_cache import two_scene_source as _source

from langocc.config import load_config
from langocc.errors import ConfigError
from langocc.model import LangOccNet
from langocc.pipeline.formats.checkpoint import latest_checkpoint, load_checkpoint, load_model
from langocc.pipeline.train.trainer import Trainer, TrainingDiverged


def _cfg(**train):
    return tiny_train_config(train)


def test_same_seed_same_losses_and_outputs(tmp_path):
    a = Trainer(_cfg(), _source(), tmp_path / "a").fit()
    b = Trainer(_cfg(), _source(), tmp_path / "b").fit()
    assert a.steps == 4 and _losses(a.history) == _losses(b.history)
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4]
    assert {"loss", "lr", "rays_per_s", "grad_norm", "opacity"} <= set(lines[0])
    assert (tmp_path / "a" / "loss.png").stat().st_size > 1000
    state = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    assert state["step"] == 4 and state["config"]["name"] == "tiny" and state["ema"] is not None
    model, cfg, _ = load_model(tmp_path / "a" / "checkpoint.pt")
    assert isinstance(model, LangOccNet) and not model.training


def test_cpu_training_is_bit_identical_at_two_threads(tmp_path):
    """The trainer turns on torch's deterministic kernels on the CPU, so two runs agree exactly (not only
    rounded) at the thread count the cpu preset uses."""
    threads = torch.get_num_threads()
    try:
        a = Trainer(_cfg(num_threads=2), _source(), tmp_path / "a").fit()
        assert torch.are_deterministic_algorithms_enabled()
        b = Trainer(_cfg(num_threads=2), _source(), tmp_path / "b").fit()
    finally:
        torch.set_num_threads(threads)
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]


def test_resume_continues_with_the_same_losses(tmp_path):
    full = Trainer(_cfg(), _source(), tmp_path / "full").fit()
    run = tmp_path / "cut"
    cut_after_step_2(tmp_path / "full", run)  # simulate a crash right after the step-2 checkpoint
    resumed = Trainer(_cfg(), _source(), run, resume=True).fit()
    assert resumed.steps == 4
    assert _losses(resumed.history) == _losses(full.history)
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    a = load_checkpoint(tmp_path / "full" / "checkpoint.pt")["model"]
    b = load_checkpoint(run / "checkpoint.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_a_different_config(tmp_path):
    Trainer(_cfg(max_steps=2), _source(), tmp_path / "r").fit()
    with pytest.raises(ConfigError, match="train.lr"):
        Trainer(_cfg(max_steps=2, lr=5e-4), _source(), tmp_path / "r", resume=True)
    # a checkpoint written before a config field existed resumes when the field is at its default
    path = latest_checkpoint(tmp_path / "r")
    state = torch.load(path, weights_only=False)
    del state["config"]["data"]["augment"]
    path.unlink()  # a hard link of the step file: write a file of its own
    torch.save(state, path)
    Trainer(_cfg(max_steps=2), _source(), tmp_path / "r", resume=True)
    with pytest.raises(ConfigError, match="data.augment.bda_flip"):
        bda = _cfg(max_steps=2)
        bda.data.augment.bda_flip = True
        Trainer(bda, _source(), tmp_path / "r", resume=True)


class _NaNAfter(LangOccNet):
    """LangOccNet whose density turns NaN from the 3rd forward on (a diverging run)."""

    calls = 0

    def forward(self, images, K, T_ego_cam):
        out = super().forward(images, K, T_ego_cam)
        type(self).calls += 1
        if type(self).calls >= 3:
            out.density = out.density * float("nan")
        return out


def test_nan_loss_stops_naming_step_and_sample_and_keeps_last_good_checkpoint(tmp_path):
    _NaNAfter.calls = 0
    tr = Trainer(_cfg(), _source(), tmp_path / "nan", model_factory=_NaNAfter)
    with pytest.raises(TrainingDiverged) as info:
        tr.fit()
    msg = str(info.value)
    assert "step 3" in msg and "-kf" in msg and "last.pt" in msg
    assert load_checkpoint(tmp_path / "nan" / "checkpoints" / "last.pt")["step"] == 2
    assert not (tmp_path / "nan" / "checkpoint.pt").exists()


def test_init_from_starts_from_the_checkpoint_weights_with_a_fresh_schedule(tmp_path):
    Trainer(_cfg(), _source(), tmp_path / "pre").fit()
    ckpt = tmp_path / "pre" / "checkpoint.pt"
    ft = Trainer(_cfg(init_from=str(ckpt), density_init=0.5), _source(), tmp_path / "ft")
    pre = load_checkpoint(ckpt)["model"]
    assert ft.step == 0 and all(torch.equal(v, pre[k]) for k, v in ft.model.state_dict().items())
    assert ft.fit().steps == 4  # a fresh schedule: max_steps counts from 0 again


def test_init_from_refuses_a_missing_file_and_another_architecture(tmp_path):
    with pytest.raises(ConfigError, match="init_from.*nope.pt"):
        Trainer(_cfg(init_from=str(tmp_path / "nope.pt")), _source(), tmp_path / "a")
    Trainer(_cfg(), _source(), tmp_path / "pre").fit()
    other = load_config("tiny", {"model": {"feature_dim": 16}, "data": {"rays_per_sample": 128},
                                 "train": {"max_steps": 1, "init_from": str(tmp_path / "pre" / "checkpoint.pt")}})
    with pytest.raises(ConfigError, match=r"pre/checkpoint.pt does not fit this model .*mismatched"):
        Trainer(other, _source(), tmp_path / "b")


def test_init_from_refuses_a_checkpoint_of_another_feature_space(tmp_path):
    Trainer(_cfg(), _source(), tmp_path / "pre", extra_state={"model_feature_space": {"dim": 8, "reducer_id": "a"}}).fit()
    with pytest.raises(ConfigError, match="predicts features in"):
        Trainer(_cfg(init_from=str(tmp_path / "pre" / "checkpoint.pt")), _source(), tmp_path / "b",
                extra_state={"model_feature_space": {"dim": 8, "reducer_id": "b"}})


def test_lidar_carving_adds_its_weighted_term(tmp_path):
    weight = 2.0
    plain = Trainer(_cfg(), _source(), tmp_path / "plain").fit()
    cfg = _cfg()
    cfg.loss.lidar_carving_weight = weight
    aux = Trainer(cfg, _source(), tmp_path / "aux").fit()
    first = aux.history[0]
    assert first["carving_loss"] > 0 and "carving_loss" not in plain.history[0]
    # same weights and rays at step 1: the total differs from the plain loss by exactly the weighted term
    assert first["loss"] == pytest.approx(plain.history[0]["loss"] + weight * first["carving_loss"], rel=1e-4)
    cfg.loss.lidar_carving_weight = -1.0
    with pytest.raises(ConfigError, match="lidar_carving_weight=-1.0 must be >= 0"):
        Trainer(cfg, _source(), tmp_path / "neg")
    cfg.loss.lidar_carving_weight, cfg.loss.carving_rays = 1.0, 0
    with pytest.raises(ConfigError, match="carving_rays=0 >= 1"):
        Trainer(cfg, _source(), tmp_path / "no_rays")


def test_depth_supervision_adds_its_weighted_term_on_the_centre_cameras(tmp_path):
    from langocc.pipeline.train.batch import collate
    from langocc.pipeline.train.stream import temporal_windows

    cfg = _cfg()
    cfg.loss.depth_supervision_weight = 3.0
    t = Trainer(cfg, _source(), tmp_path / "depth")
    key = t.epoch_plan(0).samples[0]
    window = dict(temporal_windows(t.source.iter_keyframes(key.scene_name), t.horizon))[key.index]
    sample = t.sample_builder(0)(key, window)
    (H, W), s = cfg.model.image_size, cfg.model.feature_stride
    assert sample.depth_target.shape == (len(window[t.horizon].cameras), -(-H // s), -(-W // s))
    assert (sample.depth_target >= 0).any()  # the tiny world's LiDAR reaches the cameras' depth maps
    batch = collate([sample])
    with_depth, stats = t.loss_of(batch, training=False)
    t.cfg.loss.depth_supervision_weight = 0.0
    without, _ = t.loss_of(batch, training=False)
    assert stats["depth_loss"] > 0
    assert with_depth.item() == pytest.approx(without.item() + 3.0 * stats["depth_loss"], rel=1e-4)
    cfg.loss.depth_supervision_weight = -1.0
    with pytest.raises(ConfigError, match="depth_supervision_weight=-1.0 must be >= 0"):
        Trainer(cfg, _source(), tmp_path / "neg")


def test_objective_terms_compose_to_the_loss_of_a_step(tmp_path):
    """loss_of = loss.weight x the rendering distillation (+ the carving term): loss.weight scales the loss."""
    from langocc.pipeline.train.batch import collate
    from langocc.pipeline.train.objective import feature_loss, render_target
    from langocc.pipeline.train.stream import temporal_windows

    cfg = _cfg()
    t = Trainer(cfg, _source(), tmp_path / "w1")
    key = t.epoch_plan(0).samples[0]
    window = dict(temporal_windows(t.source.iter_keyframes(key.scene_name), t.horizon))[key.index]
    batch = collate([t.sample_builder(0)(key, window)])
    one, stats = t.loss_of(batch, training=False)  # no jitter: the same samples
    assert set(stats) == {"opacity", "density_mean", "finite"} and stats["finite"]
    t.cfg.loss.weight = 3.0
    three, _ = t.loss_of(batch, training=False)
    assert three.item() == pytest.approx(3.0 * one.item(), rel=1e-5)
    assert render_target(cfg.loss) == "features" and feature_loss(cfg.loss).keywords == {"normalize_pred": True}
    cfg.loss.name = "rgb_mse"
    assert render_target(cfg.loss) == "rgb" and feature_loss(cfg.loss).__name__ == "rgb_mse"


def test_num_input_frames_feeds_the_previous_keyframes_cameras_to_the_encoder(tmp_path):
    """data.num_input_frames=2 at horizon 0: the stream's window still reaches keyframe t-1 and the encoder gets both
    keyframes' cameras with n_frames=2."""
    cfg = tiny_train_config(data={"horizon": 0, "num_input_frames": 2})
    t = Trainer(cfg, _source(), tmp_path / "f2")
    seen, forward = [], t.model.encoder.forward

    def recording(images, K, T, **kw):
        seen.append((images.shape[1], kw))
        return forward(images, K, T, **kw)
    t.model.encoder.forward = recording
    run = t.fit()
    assert run.steps == 4 and t.horizon == 1
    assert seen == [(12, {"n_frames": 2, "return_depth": True})] * 4  # 6 cameras of t and 6 of t-1
    with pytest.raises(ConfigError, match="num_input_frames.*must be >= 1"):
        Trainer(tiny_train_config(data={"num_input_frames": 0}), _source(), tmp_path / "bad")
