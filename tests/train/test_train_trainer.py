"""The trainer on small in-memory scenes: deterministic, exact resume, NaN stops with the last good checkpoint."""
import json
import math

import pytest
import torch
from fake_cache import cut_after_step_2, tiny_train_config
from fake_cache import rounded_losses as _losses
from fake_cache import two_scene_source as _source

from langocc.config import load_config
from langocc.errors import ConfigError
from langocc.model import LangOccNet
from langocc.pipeline.train.checkpoint import latest_checkpoint, load_checkpoint, load_model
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


def _with_head(cfg):
    """The plain loss on a model with the image head (same initial weights as the distilling run's model)."""
    cfg.model.image_head = True
    return LangOccNet(cfg)


@pytest.mark.parametrize("key,stat,weight", [("depth_weight", "depth_loss", 1.0),
                                             ("lidar_occupancy_weight", "occupancy_loss", 0.5),
                                             ("lidar_carving_weight", "carving_loss", 2.0),
                                             ("image_distill_weight", "image_distill_loss", 0.5)])
def test_lidar_losses_add_their_term_and_need_lidar_rays(tmp_path, key, stat, weight):
    plain = Trainer(_cfg(), _source(), tmp_path / "plain").fit()
    cfg = _cfg()
    setattr(cfg.loss, key, weight)
    if key == "image_distill_weight":
        with pytest.raises(ConfigError, match=r"image_distill_weight=0.5 .*exactly when model.image_head=true"):
            Trainer(cfg, _source(), tmp_path / "nohead")
        cfg.model.image_head = True
        plain = Trainer(_cfg(), _source(), tmp_path / "plain_head", model_factory=_with_head).fit()
    aux = Trainer(cfg, _source(), tmp_path / "aux").fit()
    first = aux.history[0]
    assert first[stat] > 0 and stat not in plain.history[0]
    # same weights and rays at step 1: the total differs from the plain loss by exactly the weighted term
    assert first["loss"] == pytest.approx(plain.history[0]["loss"] + weight * first[stat], rel=1e-4)
    if key == "image_distill_weight":  # the head is a training aid: a model without it starts from these weights
        ft = Trainer(_cfg(init_from=str(tmp_path / "aux" / "checkpoint.pt")), _source(), tmp_path / "ft")
        assert "image_head.weight" not in ft.model.state_dict()
        assert torch.equal(ft.model.state_dict()["density_head.net.0.weight"],
                           load_checkpoint(tmp_path / "aux" / "checkpoint.pt")["model"]["density_head.net.0.weight"])
        # with model.lifted_image_head the 2D head is part of the voxel features: it must come with the init
        lifted = _cfg(init_from=str(tmp_path / "plain" / "checkpoint.pt"))
        lifted.model.image_head = lifted.model.lifted_image_head = True
        lifted.loss.image_distill_weight = 0.5
        with pytest.raises(ConfigError, match="missing image_head.bias"):
            Trainer(lifted, _source(), tmp_path / "lifted_from_plain")
        lifted.train.init_from = str(tmp_path / "aux" / "checkpoint.pt")
        run = Trainer(lifted, _source(), tmp_path / "lifted").fit()
        assert run.steps == 4 and math.isfinite(run.history[-1]["loss"])
        return
    if key == "lidar_carving_weight":  # carves with the cache's LiDAR pixels whatever rays the loss draws
        setattr(cfg.loss, key, -1.0)
        with pytest.raises(ConfigError, match=f"{key}=-1.0 must be >= 0"):
            Trainer(cfg, _source(), tmp_path / "neg")
        return
    cfg.data.ray_source = "grid"
    with pytest.raises(ConfigError, match=f"{key}.*ray_source=lidar"):
        Trainer(cfg, _source(), tmp_path / "grid")


def _distill(cfg, weight=0.5):
    cfg.model.image_head = True
    cfg.loss.image_distill_weight = weight
    return cfg


def test_image_only_trains_the_2d_path_alone_and_its_checkpoint_starts_a_lifted_run(tmp_path):
    t = Trainer(_distill(_cfg(image_only=True)), _source(), tmp_path / "2d")
    init = {k: v.clone() for k, v in t.model.state_dict().items()}
    run = t.fit()
    assert run.steps == 4 and "opacity" not in run.history[0] and run.history[0]["images_per_s"] > 0
    full = Trainer(_distill(_cfg()), _source(), tmp_path / "full").fit()
    # step 1, same weights and keyframe: the loss is the full run's weighted distillation term, nothing rendered
    assert run.history[0]["image_distill_loss"] == pytest.approx(full.history[0]["image_distill_loss"], rel=1e-5)
    assert run.history[0]["loss"] == pytest.approx(0.5 * full.history[0]["image_distill_loss"], rel=1e-5)
    after = t.model.state_dict()
    changed = {k.split(".")[0] for k in after if not torch.equal(after[k], init[k])}
    assert changed == {"encoder", "image_head"}  # the 3D decoder and heads keep their weights
    lifted = _distill(_cfg(init_from=str(tmp_path / "2d" / "checkpoint.pt")))
    lifted.model.lifted_image_head = True
    tr = Trainer(lifted, _source(), tmp_path / "lifted")
    assert torch.equal(tr.model.state_dict()["image_head.weight"], after["image_head.weight"])
    assert tr.fit().steps == 4


def test_image_only_needs_the_2d_head_and_no_lidar_term(tmp_path):
    with pytest.raises(ConfigError, match="train.image_only .* model.image_head=true"):
        Trainer(_cfg(image_only=True), _source(), tmp_path / "a")
    cfg = _distill(_cfg(image_only=True))
    cfg.loss.lidar_carving_weight = 1.0
    with pytest.raises(ConfigError, match="loss.lidar_carving_weight must be 0"):
        Trainer(cfg, _source(), tmp_path / "b")


def test_image_distill_balance_reaches_both_training_paths(tmp_path):
    def first(image_only, balance):
        cfg = _distill(_cfg(image_only=image_only))
        cfg.loss.image_distill_balance = balance
        cfg.train.max_steps = 1
        return Trainer(cfg, _source(), tmp_path / f"{image_only}_{balance}").fit().history[0]["image_distill_loss"]

    balanced = first(False, 0.9)
    # same weights and keyframe at step 1: the two paths weigh the cells alike, and not as the plain cell mean
    assert first(True, 0.9) == pytest.approx(balanced, rel=1e-5)
    assert abs(balanced - first(False, 0.0)) > 1e-4
    cfg = _distill(_cfg())
    cfg.loss.image_distill_balance = 1.5
    with pytest.raises(ConfigError, match=r"image_distill_balance=1.5 must be a cosine threshold"):
        Trainer(cfg, _source(), tmp_path / "bad")
    cfg = _cfg()
    cfg.loss.image_distill_balance = 0.9  # without the loss it weighs, the setting would do nothing
    with pytest.raises(ConfigError, match=r"needs loss.image_distill_weight > 0"):
        Trainer(cfg, _source(), tmp_path / "no_distill")


def test_region_weights_are_kept_per_keyframe_without_ida_and_change_no_loss(tmp_path):
    def run(name, keep=True, ida=False):
        cfg = _distill(_cfg(image_only=True, max_steps=8))
        cfg.loss.image_distill_balance = 0.9
        if ida:
            cfg.data.augment.ida_flip = True
        t = Trainer(cfg, _source(), tmp_path / name)
        if not keep:
            t.region_weights = None
        return t, t.fit()

    kept, a = run("kept")
    assert len(kept.region_weights) == 6 and kept.region_weights.hits == 8 - 6  # 2 scenes x 3 keyframes
    _, b = run("computed", keep=False)
    assert [h["image_distill_loss"] for h in a.history] == [h["image_distill_loss"] for h in b.history]
    flipped, _ = run("ida", ida=True)
    assert flipped.region_weights is None  # warped maps differ at each visit: the loss computes its weights


def test_freeze_keeps_the_named_submodules_and_their_batch_norm_statistics(tmp_path):
    """train.freeze=[encoder, image_head]: after a lifted run those weights and BN buffers are the init's, the 3D
    part has learnt; an unknown or ill-typed name is a ConfigError."""
    cfg = _distill(_cfg(freeze=["encoder", "image_head"]))
    cfg.model.lifted_image_head = True
    t = Trainer(cfg, _source(), tmp_path / "frozen")
    init = {k: v.clone() for k, v in t.model.state_dict().items()}
    assert all(not p.requires_grad for p in t.model.encoder.parameters())
    assert t.fit().steps == 4
    after = t.model.state_dict()
    changed = {k.split(".")[0] for k in after if not torch.equal(after[k], init[k])}
    assert "encoder" not in changed and "image_head" not in changed and "decoder" in changed
    assert any("running_mean" in k for k in after if k.startswith("encoder."))  # BN buffers exist and stayed
    # a frozen 2D path gets no gradient from the distillation term: it is logged, and not part of the loss
    heavy = _distill(_cfg(freeze=["encoder", "image_head"]), weight=50.0)
    heavy.model.lifted_image_head = True
    h = Trainer(heavy, _source(), tmp_path / "heavy")
    assert not h.distill_trains and t.distill_trains is False
    hist = h.fit().history
    assert _losses(hist) == _losses(t.history) and all(r["image_distill_loss"] > 0 for r in hist)
    moving = Trainer(_distill(_cfg()), _source(), tmp_path / "moving")
    m0 = {k: v.clone() for k, v in moving.model.state_dict().items()}
    moving.fit()
    assert any(not torch.equal(v, m0[k]) for k, v in moving.model.state_dict().items() if k.startswith("encoder."))
    for bad, match in [(["encodr"], "no submodule 'encodr'"), ("encoder", "must be a list")]:
        with pytest.raises(ConfigError, match=match):
            Trainer(_cfg(freeze=bad), _source(), tmp_path / "bad")
    with pytest.raises(ConfigError, match="leaves no parameter"):
        Trainer(_cfg(freeze=["encoder", "decoder", "density_head", "feature_head"]), _source(), tmp_path / "all")


def test_num_input_frames_feeds_the_previous_keyframes_cameras_to_the_encoder(tmp_path):
    """data.num_input_frames=2 at horizon 0: the stream's window still reaches keyframe t-1, the encoder gets both
    keyframes' cameras with n_frames=2, and the 2D distillation reads the current keyframe's cameras only."""
    cfg = _distill(tiny_train_config(data={"horizon": 0, "num_input_frames": 2}))
    cfg.model.encoder = "voxel_sampling"
    t = Trainer(cfg, _source(), tmp_path / "f2")
    seen, encode = [], t.model.encoder.encode

    def recording(images, K, T, **kw):
        seen.append((images.shape[1], kw))
        return encode(images, K, T, **kw)
    t.model.encoder.encode = recording
    run = t.fit()
    assert run.steps == 4 and t.horizon == 1 and all(r["image_distill_loss"] > 0 for r in run.history)
    assert seen == [(12, {"n_frames": 2})] * 4  # 6 cameras of t and 6 of t-1
    with pytest.raises(ConfigError, match="num_input_frames must be >= 1"):
        Trainer(tiny_train_config(data={"num_input_frames": 0}), _source(), tmp_path / "bad")
