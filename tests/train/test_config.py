"""langocc.config: the presets load and type-check, unknown keys and wrong types are one-line errors naming the key,
``inherit`` merges, and a config survives the round trip through a checkpoint's dict."""
import pytest

from langocc.config import ExperimentConfig, config_from_dict, config_to_dict, load_config
from langocc.errors import ConfigError


@pytest.mark.parametrize("name", ["paper", "cpu", "tiny"])
def test_presets_load_and_round_trip(name):
    cfg = load_config(name)
    assert isinstance(cfg, ExperimentConfig) and cfg.name == name
    assert config_from_dict(config_to_dict(cfg)) == cfg
    # budgets are steps: a max_steps or the epochs
    assert cfg.train.max_steps is not None or cfg.train.epochs >= 1


def test_the_cpu_preset_changes_the_papers_sizes_and_keeps_its_method():
    paper, cpu = load_config("paper"), load_config("cpu")
    assert cpu.grid.shape == (80, 80, 16) and cpu.model.backbone == "efficientnet_lite0" and cpu.train.batch_size == 1
    assert cpu.data.horizon == paper.data.horizon == 12 and cpu.data.ray_source == paper.data.ray_source == "lidar"
    assert cpu.train.max_steps is None and cpu.train.epochs == 6


@pytest.mark.parametrize("overrides,match", [
    ({"train": {"lrr": 1}}, r"paper.yaml.train: unknown key 'lrr' \(known: .*batch_size"),
    ({"nope": {}}, "unknown key 'nope'"),
    ({"train": {"max_minutes": 9.0}}, "unknown key 'max_minutes'"),
    ({"model": {"encoder": "lss"}}, "unknown key 'encoder'"),
    ({"model": {"image_head": True}}, "unknown key 'image_head'"),
    ({"loss": {"depth_weight": 1.0}}, "unknown key 'depth_weight'"),
    ({"train": {"lr": "fast"}}, r"train.lr: expected a number, got 'fast'"),
    ({"train": {"max_steps": 1.5}}, "train.max_steps: expected an integer"),
    ({"model": {"rgb_head": 1}}, "model.rgb_head: expected true/false"),
    ({"grid": {"shape": [8, 8]}}, "grid.shape: expected 3 values, got 2"),
    ({"data": {"augment": 3}}, "data.augment: expected a mapping"),
])
def test_bad_keys_and_types_are_errors_naming_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config("paper", overrides)


def test_inherit_merges_a_file_over_its_parent_and_unknown_presets_are_named(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("inherit: tiny\nname: mine\ntrain: {lr: 0.5}\ndata: {augment: {ida_flip: true}}\n")
    cfg = load_config(str(path))
    tiny = load_config("tiny")
    assert cfg.name == "mine" and cfg.train.lr == 0.5 and cfg.train.max_steps == tiny.train.max_steps
    assert cfg.data.augment.ida_flip and cfg.data.augment.ida_rotate_deg == tiny.data.augment.ida_rotate_deg
    assert cfg.grid == tiny.grid
    presets = r"cpu, cpu-lidar-pretrain, paper, tiny, tiny-lidar-pretrain"
    with pytest.raises(ConfigError, match=rf"unknown config preset 'papr' \(presets: {presets}"):
        load_config("papr")
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(str(tmp_path / "missing.yaml"))


def test_a_checkpoint_config_with_keys_of_the_training_runs_only_loads_and_an_other_architecture_is_named():
    data = config_to_dict(load_config("tiny"))
    data["train"].update(max_minutes=9.0, image_only=False, freeze=[])
    data["loss"].update(depth_weight=0.5, image_distill_weight=0.0)
    data["model"].update(encoder="lss", image_head=False, lifted_image_head=False, lifted_readout="voxels")
    assert config_from_dict(data) == load_config("tiny")
    data["model"]["encoder"] = "voxel_sampling"
    with pytest.raises(ConfigError, match=r"checkpoint config: model.encoder='voxel_sampling' .*only model.encoder='lss'"):
        config_from_dict(data)
    with pytest.raises(ConfigError, match="unknown key 'max_minutes'"):
        load_config("tiny", {"train": {"max_minutes": 9.0}})  # YAML and --set know none of them
