"""The training settings that only the trainer's glue reads: each one reaches what it configures, and the range checks
of :mod:`langocc.pipeline.train.checks` name the key."""
import numpy as np
import pytest
import torch
from fake_cache import tiny_train_config
from fake_cache import two_scene_source as _source

from langocc.config import config_from_dict, config_to_dict, load_config
from langocc.errors import ConfigError
from langocc.pipeline.train.batch import carving_options, lidar_rays_kept, ray_limits
from langocc.pipeline.train.checks import check_train_config
from langocc.pipeline.train.distributed import resolve_device
from langocc.pipeline.train.ema import EMA
from langocc.pipeline.train.stream import SceneLength, plan_epoch
from langocc.pipeline.train.trainer import Trainer


def test_ray_filter_grid_range_and_none():
    cfg = load_config("tiny", {"data": {"ray_filter": "grid"}})
    assert ray_limits(cfg) == {"keep_inside": tuple(cfg.grid.bounds), "max_distance": cfg.render.far}
    cfg.data.ray_filter = "range"  # the authors': near <= distance < far, anywhere
    assert ray_limits(cfg) == {"keep_inside": None, "min_distance": cfg.render.near, "max_distance": cfg.render.far,
                               "max_inclusive": False}
    cfg.data.ray_filter = "none"
    assert ray_limits(cfg) == {"keep_inside": None, "max_distance": None}
    cfg.data.ray_filter = "inside"
    with pytest.raises(ConfigError, match="data.ray_filter"):
        ray_limits(cfg)


def test_range_filter_keeps_near_to_just_below_far_anywhere():
    from langocc.pipeline.train.batch import CameraLidar

    dist = np.array([0.04, 0.05, 10.0, 39.999, 40.0, np.nan])
    d = np.tile([[0.0, 0.0, 1.0]], (6, 1))
    pts = d * np.nan_to_num(dist)[:, None] + [100.0, 0.0, 0.0]  # far outside any grid: the range filter ignores it
    cam = CameraLidar(np.zeros((6, 3)), d, dist, pts)
    cfg = load_config("tiny", {"data": {"ray_filter": "range"}, "render": {"near": 0.05, "far": 40.0}})
    assert lidar_rays_kept(cam, **ray_limits(cfg)).tolist() == [1, 2, 3]
    cfg.data.ray_filter = "grid"
    assert lidar_rays_kept(cam, **ray_limits(cfg)).tolist() == []


def test_a_checkpoint_config_with_rays_inside_grid_maps_to_ray_filter():
    data = config_to_dict(load_config("tiny"))
    data["data"].pop("ray_filter")
    data["data"]["rays_inside_grid"] = False
    assert config_from_dict(data).data.ray_filter == "none"
    data["data"]["rays_inside_grid"] = True
    assert config_from_dict(data).data.ray_filter == "grid"


def test_carving_options_carry_the_beams_and_the_pixel_stride():
    cfg = load_config("tiny", {"loss": {"carving_rays": 123, "carving_pixel_stride": 4}})
    opts = carving_options(cfg)
    assert opts["carve_rays"] == 123 and opts["pixel_stride"] == 4 and opts["grid"] is cfg.grid
    assert opts["step"] == opts["margin"] == min(cfg.grid.voxel_size)


def test_shuffle_scenes_off_streams_the_scenes_in_their_order():
    scenes = [SceneLength(f"s{i}", 2) for i in range(5)]
    in_order = [s.scene_name for s in scenes]

    def first_scenes(shuffle):
        plans = [plan_epoch(scenes, seed=0, epoch=e, batch_size=1, shuffle_buffer=1, shuffle_scenes=shuffle)
                 for e in range(4)]
        return [list(dict.fromkeys(k.scene_name for k in p.samples)) for p in plans]

    assert all(order == in_order for order in first_scenes(False))
    assert any(order != in_order for order in first_scenes(True))


def test_ema_decay_sets_the_weight_of_the_running_average():
    model = torch.nn.Linear(2, 1)
    ema = EMA(model, decay=0.1)  # below the warm-up's (1 + n) / (10 + n): the decay itself from the first update
    before = {k: v.clone() for k, v in ema.state.items()}
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)
    assert torch.allclose(ema.state["weight"], 0.1 * before["weight"] + 0.9 * model.weight)
    assert torch.equal(ema.state["bias"], model.bias)  # unchanged parameter: the average stays


def test_epochs_bound_the_run_and_keep_checkpoints_prunes_the_step_files(tmp_path):
    cfg = tiny_train_config({"max_steps": None, "epochs": 2, "checkpoint_every": 2, "keep_checkpoints": 1})
    t = Trainer(cfg, _source(), tmp_path / "run")
    per_epoch = t.epoch_plan(0).n_steps
    assert per_epoch == 6 and t.total_steps == 2 * per_epoch  # 2 scenes x 3 keyframes at batch 1
    cfg.train.epochs = 1
    res = Trainer(cfg, _source(), tmp_path / "run").fit()
    assert res.stopped_by == "epochs" and res.steps == 6
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["last.pt", "step_0000006.pt"]


def test_grad_clip_bounds_the_gradient_of_a_step_and_amp_is_off_on_cpu(tmp_path):
    from langocc.pipeline.train.batch import collate

    t = Trainer(tiny_train_config({"grad_clip": 1e-3, "amp": True, "device": "cpu"}), _source(), tmp_path / "c")
    assert t.device.type == "cpu" and not t.amp  # mixed precision is for CUDA only
    _, grad_norm, _ = t._optimizer_step(collate([_first_sample(t)]))
    clipped = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in t.model.parameters() if p.grad is not None]))
    assert grad_norm > 1e-3 and float(clipped) == pytest.approx(1e-3, rel=1e-3)


def _first_sample(t):
    from langocc.pipeline.train.stream import temporal_windows

    key = t.epoch_plan(0).samples[0]
    window = dict(temporal_windows(t.source.iter_keyframes(key.scene_name), t.horizon))[key.index]
    return t.sample_builder(0)(key, window)


def test_ray_source_grid_draws_camera_pixel_rays_without_lidar_distances(tmp_path):
    t = Trainer(tiny_train_config(data={"ray_source": "grid"}), _source(), tmp_path / "g")
    s = _first_sample(t)
    assert s.n_rays == t.cfg.data.rays_per_sample and np.isnan(s.ray_distance).all()
    lidar = _first_sample(Trainer(tiny_train_config(), _source(), tmp_path / "l"))
    assert np.isfinite(lidar.ray_distance).all()


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError, match="train.device=cuda:1 but CUDA is not available"):
            resolve_device("cuda:1")


@pytest.mark.parametrize("section,key,value,match", [
    ("data", "ray_source", "sky", "data.ray_source must be lidar or grid"),
    ("data", "workers", -1, "data.workers=-1 must be >= 0"),
    ("data", "prefetch", 0, "data.prefetch=0 >= 1"),
    ("train", "batch_size", 0, "train.batch_size=0"),
    ("train", "log_every", 0, "train.log_every=0"),
    ("train", "max_steps", 0, "train.max_steps must be >= 1"),
])
def test_out_of_range_settings_are_one_line_errors_naming_the_key(section, key, value, match):
    # load_config rejects the numeric ones already (langocc/config_checks.py); the trainer checks configs built in
    # Python too
    import dataclasses

    base = load_config("tiny")
    cfg = dataclasses.replace(base, **{section: dataclasses.replace(getattr(base, section), **{key: value})})
    with pytest.raises(ConfigError, match=match):
        check_train_config(cfg)
    check_train_config(load_config("tiny"))
