"""``langocc benchmark``: the plan of the full and small benchmark, the selection rule, the refusal of the test
stage without a selection, and resuming, with a stand-in for the stage calls (no training)."""
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from langocc.errors import DataError
from langocc.pipeline.benchmark import (
    BenchmarkOptions,
    Paths,
    RunKey,
    plan_test,
    plan_val,
    read_selection,
    run_benchmark,
)
from langocc.pipeline.benchmark_report import best_tau, select_variant, write_selection
from langocc.pipeline.run_modalities import run_modalities


def _by_name(stages):
    return {s.name: s for s in stages}


def _selection(chosen, variants, tau=0.2):
    return {"chosen": chosen, "tau": tau, "variants": [{"variant": v, "tau": 0.15} for v in variants]}


def test_the_full_plan_runs_the_pre_registered_variants_on_val_then_the_chosen_recipe_on_test(tmp_path):
    stages = plan_val(BenchmarkOptions(out=tmp_path))
    names = [s.name for s in stages]
    assert names[:6] == ["synth", "ingest", "extract-default", "extract-maskclip-like", "fit-reducer-default",
                         "fit-reducer-maskclip-like"]
    assert names[-1] == "select"
    assert [n for n in names if n.startswith("evaluate-val-")] == [f"evaluate-val-V{i}" for i in range(1, 9)]
    by = _by_name(stages)
    synth = by["synth"].args
    assert synth[synth.index("--seed") + 1] == "1224"
    assert (synth[synth.index("--val-scenes") + 1], synth[synth.index("--test-scenes") + 1]) == ("5", "6")
    mask = by["extract-maskclip-like"].args
    assert mask[mask.index("--confusion-rate") + 1] == "0.9"
    assert "noise_std=0.1" in mask and "view_bias=0.3" in mask
    assert "--confusion-rate" not in by["extract-default"].args

    def cfg(name):
        return by[name].settings

    assert cfg("train-V1-default-reduced-s0")["model"]["backbone"] == "resnet18"
    assert by["pretrain-V1-default-reduced-s0"].args[by["pretrain-V1-default-reduced-s0"].args.index("--config") + 1] \
        == "cpu-lidar-pretrain"
    assert cfg("pretrain-V1-default-reduced-s0")["train"]["max_steps"] == 150
    fine = cfg("train-V2-default-reduced-s0")
    assert fine["model"]["backbone"] == "efficientnet_lite0" and fine["model"]["pretrained"] is True
    assert fine["train"]["lr"] == 3e-4 and fine["train"]["max_steps"] == 150
    assert fine["train"]["init_from"].endswith("V2-default-reduced-s0/pretrain/checkpoint.pt")
    assert cfg("train-V3-default-reduced-s0")["train"]["lr"] == 1e-4
    assert cfg("train-V5-default-reduced-s0")["model"]["backbone"] == "efficientnet_lite2"
    stereo = cfg("pretrain-V6-default-reduced-s0")
    assert stereo["data"]["num_input_frames"] == 2 and stereo["model"]["temporal_stereo"] is True
    assert stereo["model"]["stereo_cost"] == "correlation"  # the form V6 was registered and measured with
    paper = cfg("train-V7-default-reduced-s0")
    assert paper["loss"]["name"] == "cos_guided_mse" and paper["loss"]["normalize_pred"] is True
    assert paper["model"]["unit_features"] is False
    assert cfg("train-V8-default-reduced-s0")["grid"]["lookup"] == "centres"
    assert {cfg(f"train-V{i}-default-reduced-s0")["grid"]["lookup"] for i in range(1, 8)} == {"bounds"}
    # V4: one rendering-only stage from ImageNet weights, and nothing of LiDAR in its training
    assert "pretrain-V4-default-reduced-s0" not in by
    v4 = cfg("train-V4-default-reduced-s0")
    assert v4["data"]["ray_source"] == "grid" and not v4["loss"]["lidar_carving_weight"]
    assert v4["train"]["init_from"] is None and v4["train"]["max_steps"] == 300
    assert not run_modalities(v4).train_uses_lidar
    assert run_modalities(cfg("pretrain-V2-default-reduced-s0")).train_uses_lidar
    for s in stages:
        if s.name.startswith("evaluate-val-"):
            assert s.args[s.args.index("--split") + 1] == "val"

    test = plan_test(BenchmarkOptions(out=tmp_path), _selection("V2", [f"V{i}" for i in range(1, 9)]))
    tnames = [s.name for s in test]
    evals = [n for n in tnames if n.startswith("evaluate-test-")]
    assert len(evals) == 2 * 2 * 3 + 2  # teachers x Full / Reduced x seeds, and the V1 and V4 rows
    assert {"evaluate-test-V1-default-reduced-s0", "evaluate-test-V4-default-reduced-s0"} <= set(evals)
    assert "train-V2-default-reduced-s0" not in tnames  # the val run of the first seed is reused, not retrained
    assert "train-V2-maskclip-like-full-s2" in tnames and tnames[-1] == "report"
    tb = _by_name(test)
    full = tb["train-V2-maskclip-like-full-s2"]
    assert "--reducer" not in full.args and full.settings["train"]["seed"] == 2
    assert str(Paths(tmp_path).cache("maskclip-like")) in full.args
    ev = tb["evaluate-test-V2-default-full-s1"].args
    assert ev[ev.index("--split") + 1] == "test" and ev[ev.index("--tau") + 1] == "0.2"
    v1 = tb["evaluate-test-V1-default-reduced-s0"].args
    assert v1[v1.index("--tau") + 1] == "0.15"  # a comparison row at its own val tau
    assert len(tnames) == len(set(tnames))


def test_the_small_plan_is_the_same_pipeline_at_a_smaller_size(tmp_path):
    o = BenchmarkOptions(out=tmp_path, small=True)
    stages = plan_val(o)
    assert [s.name for s in stages if s.name.startswith("evaluate-val-")] == \
        ["evaluate-val-V1", "evaluate-val-V2", "evaluate-val-V4"]
    by = _by_name(stages)
    synth = by["synth"].args
    assert synth[synth.index("--scenes") + 1] == "8" and synth[synth.index("--test-scenes") + 1] == "2"
    assert by["train-V2-default-reduced-s0"].settings["train"]["max_steps"] == 15
    test = plan_test(o, _selection("V4", ["V1", "V2", "V4"]))
    evals = [s.name for s in test if s.name.startswith("evaluate-test-")]
    assert len(evals) == 2 * 2 * 2 + 1  # seeds 0 and 1; the no-LiDAR row is the chosen recipe itself
    assert "evaluate-test-V1-default-reduced-s0" in evals
    assert "train-V4-default-reduced-s1" in [s.name for s in test]


def test_the_test_stage_is_refused_without_a_selection(tmp_path):
    with pytest.raises(DataError, match="selection.json is missing"):
        read_selection(tmp_path)
    with pytest.raises(DataError, match="selection.json is missing"):
        plan_test(BenchmarkOptions(out=tmp_path, tiny=True))
    with pytest.raises(DataError, match="selection.json is missing"):
        run_benchmark(BenchmarkOptions(out=tmp_path, tiny=True), stage="test", runner=_no_call, echo=lambda _: None)
    # the evaluation stage itself checks too, before reading a test scene
    o = BenchmarkOptions(out=tmp_path, tiny=True)
    ev = _by_name(plan_test(o, _selection("V1", ["V1", "V4"])))["evaluate-test-V1-default-reduced-s0"]
    with pytest.raises(DataError, match="selection.json is missing"):
        ev.call(None)
    from langocc.cli.main import cli

    res = CliRunner().invoke(cli, ["benchmark", "--out", str(tmp_path / "b"), "--tiny", "--stage", "test"])
    assert res.exit_code == 2 and "selection.json is missing" in res.output


def _no_call(stage, args):
    raise AssertionError(f"no stage may run: {stage.name}")


def test_the_selection_rule():
    rows = [{"variant": "V1", "miou": 0.0500, "geometric_iou": 0.70},
            {"variant": "V2", "miou": 0.0812, "geometric_iou": 0.50},
            {"variant": "V3", "miou": 0.08123, "geometric_iou": 0.60},  # equal to V2 at 0.01 points: IoU decides
            {"variant": "V4", "miou": None, "geometric_iou": 0.99}]
    assert select_variant(rows)["variant"] == "V3"
    rows[2]["geometric_iou"] = 0.50
    assert select_variant(rows)["variant"] == "V2"  # equal on both: the first listed
    rows[0]["miou"] = 0.0813
    assert select_variant(rows)["variant"] == "V1"  # 0.01 points more
    sweep = {"tau_sweep": [{"tau": 0.3, "geometric_iou": 0.6, "miou": 0.02}, {"tau": 0.1, "geometric_iou": 0.6,
                                                                             "miou": 0.01},
                           {"tau": 0.05, "geometric_iou": 0.4, "miou": 0.05}]}
    assert best_tau(sweep) == {"tau": 0.1, "geometric_iou": 0.6, "miou": 0.01}  # best IoU, the lowest tau of a tie


def test_a_selection_that_changes_after_test_was_read_is_refused(tmp_path):
    evals = {}
    for name, miou in (("V1", 0.02), ("V2", 0.03)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(_fake_eval("val", miou, 0.6)))
        evals[name] = path
    table = [(n, n, str(p)) for n, p in evals.items()]
    sel_path = tmp_path / "selection.json"
    assert write_selection(sel_path, table)["chosen"] == "V2"
    assert write_selection(sel_path, table, refuse_change=True)["chosen"] == "V2"  # the same: fine
    evals["V1"].write_text(json.dumps(_fake_eval("val", 0.04, 0.6)))
    with pytest.raises(DataError, match="a selection after reading test is refused"):
        write_selection(sel_path, table, refuse_change=True)
    assert json.loads(sel_path.read_text())["chosen"] == "V2"


# ---------------------------------------------------------------------------------------- fake stage outputs
def _confusion(hit: int) -> list:
    m = np.zeros((18, 18), dtype=np.int64)
    m[17, 17] = 100
    m[11, 11] = 20 + hit  # driveable surface
    m[4, 4] = hit  # car
    m[4, 17] = 10
    m[17, 11] = 5
    return m.tolist()


def _query(token, scene, ap):
    return {"token": token, "query": "a red car", "split": "test", "ap": ap, "ap_visible": ap, "n_points": 100,
            "n_in_grid": 90, "n_visible": 80, "n_positive_in_grid": 10, "n_positive_visible": 8, "scene": scene}


def _fake_eval(split, miou, iou, hit=5, scenes=("synth-0002", "synth-0003")):
    kf = [{"scene": s, "sample_token": f"{s}-{k}", "confusion": _confusion(hit + k),
           "ground_height_confusion": _confusion(0)} for s in scenes for k in range(2)]
    q = [_query(f"{s}-q", s, 0.3 + 0.01 * hit) for s in scenes]
    p = [_query(f"{s}-q", s, 0.25) for s in scenes]
    return {"tau": 0.1, "tau_sweep": [{"tau": 0.1, "geometric_iou": iou, "miou": miou},
                                      {"tau": 0.2, "geometric_iou": iou - 0.01, "miou": miou}],
            "occupancy": {"geometric_iou": iou, "miou": miou, "per_class_iou": {"car": 0.2}},
            "retrieval": {"map": 0.3, "map_visible": 0.3, "per_query": q},
            "baseline_teacher_projection": {"map_visible": 0.25, "per_query": p},
            "baseline_chance": {"map": 0.1, "map_visible": 0.1},
            "modalities": {"train": ["camera", "2D teacher features"], "test": ["camera"]},
            "occupancy_per_keyframe": kf, "meta": {"split": split}}


class FakeStages:
    """Writes each stage's output (fake eval.json documents for the evaluations) and runs the real select and
    report stages on them; records every call."""

    def __init__(self, interrupt: str = ""):
        self.calls: list[tuple[str, list[str]]] = []
        self.interrupt = interrupt

    def __call__(self, stage, args):
        self.calls.append((stage.name, args))
        if stage.name == self.interrupt:
            self.interrupt = ""
            raise RuntimeError("interrupted")
        if stage.name in ("select", "report", "ablations-report"):
            stage.call(None)
            return
        stage.output.parent.mkdir(parents=True, exist_ok=True)
        if stage.name.startswith("evaluate-"):
            v4 = "-V4" in stage.name
            stage.output.write_text(json.dumps(_fake_eval(args[args.index("--split") + 1], 0.05 if v4 else 0.03,
                                                          0.6, hit=9 if v4 else 5)))
        else:
            stage.output.write_text("{}")

    def names(self):
        return [n for n, _ in self.calls]


def test_a_rerun_skips_the_completed_stages_and_resumes_an_interrupted_one(tmp_path):
    o = BenchmarkOptions(out=tmp_path, tiny=True)
    fake = FakeStages(interrupt="train-V4-default-reduced-s0")
    with pytest.raises(RuntimeError, match="interrupted"):
        run_benchmark(o, runner=fake, echo=lambda _: None)
    assert not (tmp_path / "selection.json").exists()
    assert fake.calls[-1][1][-1] == "--overwrite"  # a first start replaces whatever is in its folder

    fake = FakeStages()
    report = run_benchmark(o, runner=fake, echo=lambda _: None)
    assert fake.names()[0] == "train-V4-default-reduced-s0" and fake.calls[0][1][-1] == "--resume"
    names = fake.names()
    assert names.index("select") < min(i for i, n in enumerate(names) if n.startswith("evaluate-test-"))
    sel = json.loads((tmp_path / "selection.json").read_text())
    assert sel["chosen"] == "V4" and sel["tau"] == 0.1  # the higher val mIoU; the tau of its best val IoU
    assert {r["variant"] for r in sel["variants"]} == {"V1", "V4"}
    assert names[-1] == "report" and report.results_md == tmp_path / "results.md"
    md = report.results_md.read_text()
    assert "| Method | Train / test | IoU | mIoU |" in md and "**V4** (chosen)" in md
    assert "random weights (V1)" in md and "Teacher projected onto LiDAR (maskclip-like teacher)" in md
    assert "mAP (v) >= 1.3x the teacher projection" in md and "mAP (v) >= 1.0x" in md
    assert json.loads((tmp_path / "benchmark.json").read_text())["ran"] == report.ran

    fake = FakeStages()
    report = run_benchmark(o, runner=fake, echo=lambda _: None)
    assert fake.calls == [] and not report.ran  # everything complete: nothing runs

    # one training stage redone: it and what reads it rerun; the selection is the same, so no other test
    # evaluation reruns
    (tmp_path / ".stages" / "train-V1-default-reduced-s0.json").unlink()
    fake = FakeStages()
    run_benchmark(o, runner=fake, echo=lambda _: None)
    assert fake.names() == ["train-V1-default-reduced-s0", "evaluate-val-V1", "select",
                            "evaluate-test-V1-default-reduced-s0", "report"]

    fake = FakeStages()
    run_benchmark(o, stage="val", runner=fake, echo=lambda _: None)
    assert fake.calls == []


@pytest.mark.slow
def test_the_tiny_benchmark_runs_every_stage_and_resumes(tmp_path):
    from langocc.cli.main import cli

    out = tmp_path / "bench"
    res = CliRunner().invoke(cli, ["benchmark", "--out", str(out), "--tiny"])
    assert res.exit_code == 0, res.output
    sel = read_selection(out)
    assert sel["chosen"] in ("V1", "V4")
    md = (out / "results.md").read_text()
    assert "| Method | Train / test | IoU | mIoU |" in md and "mAP (v)" in md
    ev = json.loads((out / "eval-test" / f"{sel['chosen']}-maskclip-like-full-s0" / "eval.json").read_text())
    assert ev["meta"]["split"] == "test" and ev["meta"]["reduced"] is False
    res2 = CliRunner().invoke(cli, ["benchmark", "--out", str(out), "--tiny"])
    assert res2.exit_code == 0, res2.output
    assert json.loads((out / "benchmark.json").read_text())["ran"] == []


# --------------------------------------------------------------------------------------------------- ablations
def test_the_ablations_are_planned_on_the_chosen_recipe_and_reuse_its_runs(tmp_path):
    from langocc.pipeline.benchmark_ablations import ablations, plan_ablations

    o = BenchmarkOptions(out=tmp_path)
    sel = _selection("V8", ["V8"])
    rows = {(a.group, a.value): a for a in ablations(o, "V8")}
    assert [v for g, v in rows if g == "horizon"] == ["0", "4", "8", "12"]
    assert [v for g, v in rows if g == "L'"] == ["16", "32", "64", "128", "full"]
    for same in (("loss", "mse"), ("horizon", "12"), ("L'", "128"), ("rendering", "features")):
        assert rows[same].key == RunKey("V8")  # the chosen recipe's val run, not a second training
    assert rows[("L'", "full")].key == RunKey("V8", model="full")  # the test stage's seed-0 Full model
    stages = plan_ablations(o, sel)
    by = _by_name(stages)
    test_names = {s.name for s in plan_test(o, sel)}
    assert {"pretrain-V8-default-full-s0", "train-V8-default-full-s0"} <= test_names
    assert by["train-V8-default-full-s0"].args == _by_name(plan_test(o, sel))["train-V8-default-full-s0"].args
    assert "evaluate-val-V8" in by and not any(n.startswith("evaluate-test") for n in by)
    assert [n for n in by if n.startswith("fit-reducer")] == [f"fit-reducer-default-d{d}" for d in (16, 32, 64)]
    assert by["fit-reducer-default-d16"].args[by["fit-reducer-default-d16"].args.index("--dim") + 1] == "16"
    l16 = by["train-V8-L-16-default-reduced-s0"].args
    assert l16[l16.index("--reducer") + 1].endswith("reducer-default-d16.pt")
    assert by["train-V8-horizon-4-default-reduced-s0"].settings["data"]["horizon"] == 4
    assert by["pretrain-V8-horizon-4-default-reduced-s0"].settings["data"]["horizon"] == 4  # both stages
    cos = by["train-V8-loss-cosine-default-reduced-s0"].settings
    assert cos["loss"]["name"] == "cosine" and cos["loss"]["normalize_pred"] and not cos["model"]["unit_features"]
    assert cos["grid"]["lookup"] == "centres"  # on V8
    rgb = by["train-V8-rendering-rgb-default-reduced-s0"].settings
    assert rgb["model"]["rgb_head"] and rgb["loss"]["name"] == "rgb_l1"
    assert "pretrain-V8-rendering-rgb-no-lidar-default-reduced-s0" not in by
    nl = by["train-V8-rendering-rgb-no-lidar-default-reduced-s0"].settings
    assert nl["data"]["ray_source"] == "grid" and nl["train"]["max_steps"] == 300
    evals = [n for n in by if n.startswith("evaluate-")]
    assert len(evals) == 13 and all(by[n].args[by[n].args.index("--split") + 1] == "val" for n in evals)
    assert stages[-1].name == "ablations-report"


def test_the_ablations_are_refused_without_a_selection(tmp_path):
    from langocc.pipeline.benchmark_ablations import run_ablations

    with pytest.raises(DataError, match="selection.json is missing"):
        run_ablations(BenchmarkOptions(out=tmp_path, tiny=True), runner=_no_call, echo=lambda _: None)


def test_the_ablations_run_after_the_selection_and_write_their_tables(tmp_path):
    from langocc.pipeline.benchmark_ablations import run_ablations

    o = BenchmarkOptions(out=tmp_path, tiny=True)
    run_benchmark(o, stage="val", runner=FakeStages(), echo=lambda _: None)
    fake = FakeStages()
    report = run_ablations(o, runner=fake, echo=lambda _: None)
    names = fake.names()
    assert not any(n.startswith(("pretrain-V1-", "train-V1-", "evaluate-val-")) for n in names)  # reused, not rerun
    assert names[-1] == "ablations-report"
    md = report.results_md.read_text()
    assert "### Temporal horizon (keyframes)" in md and "| 51.59 | 10.71 | 22.7 |" in md
    assert "Val baselines: ground height IoU" in md
    rows = json.loads((tmp_path / "ablations.json").read_text())["rows"]
    assert {r["group"] for r in rows} == {"loss", "horizon", "L'", "rendering"}
    assert (tmp_path / "ablations.png").stat().st_size > 0
    fake = FakeStages()
    run_ablations(o, runner=fake, echo=lambda _: None)
    assert fake.calls == []  # complete: nothing reruns
