"""``langocc quickstart --tiny``: every stage end to end, then a rerun that skips every stage."""
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from langocc.pipeline.quickstart import QuickstartOptions, plan, run_quickstart, stage_complete


def test_plan_chains_the_stages_through_their_outputs(tmp_path):
    stages = plan(QuickstartOptions(out=tmp_path, tiny=True))
    assert [s.name for s in stages] == ["synth", "ingest", "extract-features", "fit-reducer", "pretrain", "train",
                                        "evaluate"]
    by = {s.name: s for s in stages}
    assert str(tmp_path / "dataroot") in by["ingest"].args and str(tmp_path / "mcap") in by["extract-features"].args
    assert str(tmp_path / "reducer.pt") in by["train"].args and "tiny" in by["train"].args
    assert by["pretrain"].args[by["pretrain"].args.index("--config") + 1] == "tiny-lidar-pretrain"
    assert f"train.init_from={tmp_path / 'pretrain' / 'checkpoint.pt'}" in by["train"].args
    assert not any("carving" in a for a in by["train"].args)  # the training proper is rendering only
    assert not any(stage_complete(tmp_path, s) for s in stages)
    full = {s.name: s for s in plan(QuickstartOptions(out=tmp_path, reduced=False))}
    assert "--reducer" not in full["train"].args and "cpu" in full["train"].args
    assert "cpu-lidar-pretrain" in full["pretrain"].args
    assert "train.max_steps=150" in full["pretrain"].args and "train.lr=0.0003" in full["train"].args
    scratch = plan(QuickstartOptions(out=tmp_path, init="none"))
    assert "pretrain" not in [s.name for s in scratch]
    assert not any("init_from" in a or "max_steps" in a for a in scratch[4].args)


def test_the_quickstart_runs_below_the_command_layer_and_has_no_wall_clock_budget(tmp_path):
    import ast
    import inspect

    import langocc.pipeline.quickstart as qs

    imported = [n.module for n in ast.walk(ast.parse(inspect.getsource(qs))) if isinstance(n, ast.ImportFrom)]
    assert not any(m.startswith("langocc.cli") for m in imported)
    for stage in plan(QuickstartOptions(out=tmp_path)):
        assert not any("max_minutes" in a for a in stage.args)


def test_an_interrupted_training_stage_resumes_and_a_changed_one_starts_over(tmp_path):
    calls: list[list[str]] = []
    interrupted: list[bool] = []

    def runner(stage, args: list[str]) -> None:  # a stand-in for the pipeline calls: writes each stage's output
        calls.append(args)
        out = Path(args[args.index("--out") + 1])
        if args[0] == "train" and out.name == "pretrain" and not interrupted:
            interrupted.append(True)
            raise RuntimeError("interrupted")  # the first pretrain stops part-way
        if args[0] == "fit-reducer":
            out.write_bytes(b"")
            return
        out.mkdir(parents=True, exist_ok=True)
        (out / {"synth": "splits.json", "train": "checkpoint.pt", "evaluate": "eval.json"}.get(
            args[0], "manifest.json")).write_text("{}")

    opts = QuickstartOptions(out=tmp_path, tiny=True)
    with pytest.raises(RuntimeError, match="interrupted"):
        run_quickstart(opts, runner=runner, echo=lambda _: None)
    assert calls[-1][0] == "train" and calls[-1][-1] == "--overwrite"  # a first start replaces whatever is there
    calls.clear()
    run_quickstart(opts, runner=runner, echo=lambda _: None)
    assert [c[0] for c in calls] == ["train", "train", "evaluate"]
    assert calls[0][-1] == "--resume"  # the same pretrain, interrupted: it continues
    calls.clear()
    run_quickstart(QuickstartOptions(out=tmp_path, tiny=True, finetune_lr=1e-3), runner=runner,
                   echo=lambda _: None)
    assert [c[0] for c in calls] == ["train", "evaluate"] and calls[0][-1] == "--overwrite"  # its options changed
    calls.clear()
    (tmp_path / ".stages" / "fit-reducer.json").unlink()  # an upstream stage reruns: the trainings start over,
    run_quickstart(opts, runner=runner, echo=lambda _: None)  # although their own arguments are the same
    assert [c[0] for c in calls] == ["fit-reducer", "train", "train", "evaluate"]
    assert [c[-1] for c in calls[1:3]] == ["--overwrite", "--overwrite"]


@pytest.mark.slow
def test_quickstart_tiny_runs_every_stage_and_resumes(tmp_path):
    from langocc.cli.main import cli

    out = tmp_path / "qs"
    res = CliRunner().invoke(cli, ["quickstart", "--out", str(out), "--tiny"])
    assert res.exit_code == 0, res.output
    assert "| Method | Train / test | IoU | mIoU |" in res.output and "mAP (v)" in res.output
    summary = json.loads((out / "quickstart.json").read_text())
    assert summary["ran"] == ["synth", "ingest", "extract-features", "fit-reducer", "pretrain", "train", "evaluate"]
    ev = json.loads((out / "eval" / "eval.json").read_text())
    assert ev["meta"]["reduced"] is True and ev["occupancy"]["geometric_iou"] is not None
    res2 = CliRunner().invoke(cli, ["quickstart", "--out", str(out), "--tiny"])
    assert res2.exit_code == 0, res2.output
    assert json.loads((out / "quickstart.json").read_text())["skipped"] == summary["ran"]
    assert "| Method | Train / test | IoU | mIoU |" in res2.output


def test_the_lidar_assisted_presets_are_the_training_presets_plus_carving():
    """cpu-lidar-pretrain / tiny-lidar-pretrain: their base preset with only the LiDAR carving loss switched on, and
    the recorded modalities say LiDAR at training time."""
    from langocc.config import config_to_dict, load_config
    from langocc.pipeline.run_modalities import LIDAR_CARVING, run_modalities

    for base in ("cpu", "tiny"):
        a, b = config_to_dict(load_config(base)), config_to_dict(load_config(f"{base}-lidar-pretrain"))
        assert b["loss"]["lidar_carving_weight"] == 1.0 and b["loss"]["carving_pixel_stride"] == 2
        b["loss"].update(lidar_carving_weight=a["loss"]["lidar_carving_weight"],
                         carving_pixel_stride=a["loss"]["carving_pixel_stride"])
        b["name"] = a["name"]
        assert a == b
        assert LIDAR_CARVING in run_modalities(config_to_dict(load_config(f"{base}-lidar-pretrain"))).train
        assert LIDAR_CARVING not in run_modalities(config_to_dict(load_config(base))).train


def test_an_edited_preset_reruns_its_training_stage(tmp_path, monkeypatch):
    """The completeness check hashes a training stage's resolved config, not only its command line."""
    import langocc.pipeline.quickstart as qs

    before = {s.name: qs._args_hash(s) for s in plan(QuickstartOptions(out=tmp_path, tiny=True))}
    from langocc import config as config_mod

    real = config_mod.load_config

    def edited(name, overrides=None):
        cfg = real(name, overrides)
        cfg.train.lr *= 2
        return cfg

    monkeypatch.setattr(config_mod, "load_config", edited)
    after = {s.name: qs._args_hash(s) for s in plan(QuickstartOptions(out=tmp_path, tiny=True))}
    assert after["train"] != before["train"] and after["pretrain"] != before["pretrain"]
    assert after["synth"] == before["synth"] and after["evaluate"] == before["evaluate"]
