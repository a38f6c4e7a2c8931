"""``langocc benchmark``: the pre-registered benchmark of docs/benchmark.md, resumable stage by stage.

    synth (train / val / test scenes) -> ingest -> extract-features (default oracle, MaskCLIP-like oracle)
      -> fit-reducer (one per teacher)
      -> per recipe variant: pretrain -> train -> evaluate on val          (1 seed, default teacher, Reduced)
      -> select: DIR/selection.json (the val table, the chosen variant and its tau)
      -> test: the chosen recipe, both teachers x Full / Reduced x the seeds, and the random-weights (V1) and
         no-LiDAR (V4) rows -> evaluate on test -> DIR/results.md

The stages are those of ``langocc quickstart`` (:mod:`langocc.pipeline.quickstart`: the same :class:`Stage`, the
same ``DIR/.stages/<stage>.json`` markers and the same ``--resume`` / ``--overwrite`` rule for an interrupted
training stage). A stage is skipped when its output exists and its marker records the same arguments; a stage
reruns when one of the stages it reads from reran in the same call (:attr:`BenchStage.deps`), so editing one
variant reruns that variant only.

The test stages are planned only from ``DIR/selection.json``, which the select stage writes after every val
evaluation and before any test run; without it :func:`plan_test` refuses. A test evaluation depends on the
selection through its arguments (the chosen recipe, its tau), so a select stage that reruns with the same result
reruns no test evaluation; a selection that would change after a test evaluation exists is refused: the test
scenes are read once, by the recipe chosen before.
"""
from __future__ import annotations

import json
import shlex
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

from langocc.errors import DataError
from langocc.pipeline.quickstart import (
    FINETUNE_LR,
    PRETRAIN_CONFIG,
    Stage,
    StageReport,
    ingest_stage,
    merge_overrides,
    reducer_stage,
    train_stage,
    write_json,
    write_marker,
    write_started,
    call_stage,
    stage_complete,
    training_flag,
)

WORLD_SEED = 1224
"""The benchmark world's seed: no figure or preset was tuned on it (the quickstart world is seed 0)."""

TEACHERS: dict[str, dict] = {
    "default": {},
    "maskclip-like": {"confusion_rate": 0.9, "noise_std": 0.1, "view_bias": 0.3},
}
"""Oracle teacher options of each teacher (docs/features.md: the MaskCLIP-like one's projection scores about
MaskCLIP's 14.9 mAP (v))."""

IMAGENET_LITE0 = {"model": {"backbone": "efficientnet_lite0", "pretrained": True}}
SELECTION = "selection.json"
RESULTS = "results.md"
MODELS = ("reduced", "full")


@dataclass(frozen=True)
class Variant:
    """One recipe compared on val: the same overrides on both training stages."""

    name: str
    title: str
    overrides: dict = field(default_factory=dict)
    pretrain: bool = True
    """A LiDAR space-carving pretrain stage, then the rendering-only training from its weights; False: one
    rendering-only stage of pretrain + finetune steps with the preset's own learning rate."""
    finetune_lr: float = FINETUNE_LR


def variants() -> dict[str, Variant]:
    """The pre-registered variants V1..V8 (docs/benchmark.md). Each pins what it was registered with, so a preset's
    default does not change a variant: V1-V7 the authors' grid lookup (``bounds``), V8 the voxel-centre one."""
    authors = {"grid": {"lookup": "bounds"}}
    lite0 = merge_overrides(IMAGENET_LITE0, authors)
    out = [
        Variant("V1", "ResNet-18 random init, LiDAR-carving pretrain",
                merge_overrides({"model": {"backbone": "resnet18", "pretrained": False}}, authors)),
        Variant("V2", "EfficientNet-Lite0 ImageNet, LiDAR-carving pretrain", lite0),
        Variant("V3", "V2 with fine-tune lr 1e-4", lite0, finetune_lr=1e-4),
        Variant("V4", "EfficientNet-Lite0 ImageNet, no LiDAR in training (grid rays, no pretrain)",
                merge_overrides(lite0, {"data": {"ray_source": "grid"}}), pretrain=False),
        Variant("V5", "EfficientNet-Lite2 ImageNet, LiDAR-carving pretrain",
                merge_overrides({"model": {"backbone": "efficientnet_lite2", "pretrained": True}}, authors)),
        Variant("V6", "V2 with temporal stereo (2 input keyframes)",
                merge_overrides(lite0, {"data": {"num_input_frames": 2},
                                       "model": {"temporal_stereo": True, "stereo_cost": "correlation"}})),
        Variant("V7", "V2 with the paper's loss (cos-guided MSE, normalised prediction)",
                merge_overrides(lite0, {"loss": {"name": "cos_guided_mse", "normalize_pred": True},
                               "model": {"unit_features": False}})),
        Variant("V8", "V2 with grid.lookup centres", merge_overrides(lite0, {"grid": {"lookup": "centres"}})),
    ]
    return {v.name: v for v in out}


RANDOM_WEIGHTS_ROW = "V1"
NO_LIDAR_ROW = "V4"


@dataclass
class BenchmarkOptions:
    """The world, budgets and variants of the benchmark (defaults: docs/benchmark.md, about 2 h on 2 cores)."""

    out: Path
    small: bool = False
    """The 15-minute version: fewer scenes, keyframes, steps, seeds and variants, the same stages."""
    tiny: bool = False
    """The test version (tiny presets, 3 scenes x 3 keyframes; a few minutes)."""
    world_seed: int = WORLD_SEED
    train_scenes: int = 12
    val_scenes: int = 5
    test_scenes: int = 6
    frames: int = 20
    image_scale: float = 0.25
    config: str = "cpu"
    pretrain_steps: int = 150
    finetune_steps: int = 150
    seeds: tuple = (0, 1, 2)
    """Seeds of every test run of the chosen recipe (the val comparison uses the first)."""
    variants: tuple = ("V1", "V2", "V3", "V4", "V5", "V6", "V7", "V8")
    reducer_dim: int = 128
    eval_every: int = 4
    """Score every N-th keyframe of each held-out scene, plus every keyframe with a retrieval query."""
    device: str = "cpu"
    workers: int = 2

    def resolved(self) -> "BenchmarkOptions":
        common = dict(out=self.out, world_seed=self.world_seed, device=self.device, workers=self.workers)
        if self.tiny:
            return BenchmarkOptions(**common, tiny=True, train_scenes=1, val_scenes=1, test_scenes=1, frames=3,
                                    image_scale=0.1, config="tiny", pretrain_steps=2, finetune_steps=2, seeds=(0,),
                                    variants=("V1", "V4"), reducer_dim=16, eval_every=1)
        if self.small:
            return BenchmarkOptions(**common, small=True, train_scenes=4, val_scenes=2, test_scenes=2, frames=8,
                                    pretrain_steps=15, finetune_steps=15, seeds=(0, 1), variants=("V1", "V2", "V4"),
                                    eval_every=4)
        return self

    @property
    def scenes(self) -> int:
        return self.train_scenes + self.val_scenes + self.test_scenes


@dataclass
class BenchStage(Stage):
    deps: tuple = ()
    """Names of the stages whose outputs this one reads: when one of them reruns, this one reruns too."""
    internal: bool = False
    """Not a ``langocc`` command of its own (select, report): printed by what it writes."""


@dataclass
class BenchmarkReport(StageReport):
    selection: Optional[Path] = None
    results_md: Optional[Path] = None


@dataclass(frozen=True)
class RunKey:
    """One trained model: recipe variant, teacher, Full / Reduced, seed."""

    variant: str
    teacher: str = "default"
    model: str = "reduced"
    seed: int = 0

    @property
    def tag(self) -> str:
        return f"{self.variant}-{self.teacher}-{self.model}-s{self.seed}"


class Paths:
    """Where every stage of ``out`` writes."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.dataroot, self.mcap = self.out / "dataroot", self.out / "mcap"
        self.selection, self.results = self.out / SELECTION, self.out / RESULTS

    def cache(self, teacher: str) -> Path:
        return self.out / f"cache-{teacher}"

    def reducer(self, teacher: str, dim: Optional[int] = None) -> Path:
        """The teacher's reducer; ``dim``: one of another L' than the benchmark's (the L' ablation)."""
        return self.out / (f"reducer-{teacher}.pt" if dim is None else f"reducer-{teacher}-d{dim}.pt")

    def run(self, key: RunKey, stage: str) -> Path:
        return self.out / "runs" / key.tag / stage

    def checkpoint(self, key: RunKey) -> Path:
        return self.run(key, "run") / "checkpoint.pt"

    def val_eval(self, variant: str) -> Path:
        return self.out / "eval-val" / variant

    def test_eval(self, key: RunKey) -> Path:
        return self.out / "eval-test" / key.tag


# ------------------------------------------------------------------------------------------------ data stages
def _synth_stage(o: BenchmarkOptions, p: Paths) -> BenchStage:
    def call(_flag) -> None:
        from langocc.pipeline.synth import SynthConfig, generate_dataroot

        cfg = SynthConfig(scenes=o.scenes, frames=o.frames, seed=o.world_seed, image_scale=o.image_scale,
                          val_scenes=o.val_scenes, test_scenes=o.test_scenes, workers=o.workers)
        cfg.validate()
        generate_dataroot(cfg, p.dataroot, progress=True)

    args = ["synth", "--out", str(p.dataroot), "--scenes", str(o.scenes), "--frames", str(o.frames), "--seed",
            str(o.world_seed), "--image-scale", str(o.image_scale), "--val-scenes", str(o.val_scenes),
            "--test-scenes", str(o.test_scenes), "--workers", str(o.workers)]
    return BenchStage("synth", args, p.dataroot / "splits.json", call)


def _extract_stage(o: BenchmarkOptions, p: Paths, teacher: str) -> BenchStage:
    from langocc.config import load_config

    h, w = load_config(o.config).model.image_size
    options = TEACHERS[teacher]
    cache = p.cache(teacher)

    def call(_flag) -> None:
        from tqdm import tqdm

        from langocc.pipeline.extract_features import ExtractConfig, run_extraction

        cfg = ExtractConfig(mcap_dir=str(p.mcap), out_dir=str(cache), teacher="oracle",
                            teacher_options={**options, "device": o.device}, image_size=(h, w))
        with tqdm(unit="img", desc=f"extract-features ({teacher})", disable=None) as bar:
            run_extraction(cfg, on_images=bar.update)

    args = ["extract-features", "--mcap", str(p.mcap), "--out", str(cache), "--teacher", "oracle", "--image-size",
            f"{h}x{w}", "--device", o.device]
    if "confusion_rate" in options:
        args += ["--confusion-rate", str(options["confusion_rate"])]
    for k, v in options.items():
        if k != "confusion_rate":
            args += ["--teacher-option", f"{k}={v}"]
    return BenchStage(f"extract-{teacher}", args, cache / "manifest.json", call, deps=("ingest",))


def as_bench(stage: Stage, name: str, deps: tuple) -> BenchStage:
    return BenchStage(name, stage.args, stage.output, stage.call, trains=stage.trains, settings=stage.settings,
                      deps=deps)


def reducer_name(teacher: str, dim: Optional[int] = None) -> str:
    """The name of the stage that fits the teacher's reducer (of L' ``dim`` when given)."""
    return f"fit-reducer-{teacher}" + ("" if dim is None else f"-d{dim}")


def data_stages(o: BenchmarkOptions, p: Paths) -> list[BenchStage]:
    stages = [_synth_stage(o, p), as_bench(ingest_stage(p.dataroot, p.mcap), "ingest", ("synth",))]
    for t in TEACHERS:
        stages.append(_extract_stage(o, p, t))
    for t in TEACHERS:
        stages.append(as_bench(reducer_stage(o, p.cache(t), p.reducer(t)), reducer_name(t), (f"extract-{t}",)))
    return stages


# -------------------------------------------------------------------------------------------- training stages
def training_stages(o: BenchmarkOptions, p: Paths, v: Variant, key: RunKey,
                    reducer_dim: Optional[int] = None) -> list[BenchStage]:
    """The pretrain and train stages of one model (or the one rendering-only stage of a variant without a
    pretrain). ``reducer_dim``: a Reduced model on the reducer of that L' (:func:`reducer_name`) instead of the
    benchmark's."""
    cache = p.cache(key.teacher)
    reducer = p.reducer(key.teacher, reducer_dim) if key.model == "reduced" else None
    data_deps = (f"extract-{key.teacher}",) + ((reducer_name(key.teacher, reducer_dim),) if reducer else ())
    seed = {"train": {"seed": key.seed}}
    if not v.pretrain:
        over = merge_overrides(merge_overrides(v.overrides, seed), {"train": {"max_steps": o.pretrain_steps + o.finetune_steps}})
        return [as_bench(train_stage("train", o.config, cache, reducer, p.run(key, "run"), over),
                          f"train-{key.tag}", data_deps)]
    if o.config not in PRETRAIN_CONFIG:
        raise ValueError(f"no LiDAR-assisted pretrain preset for config {o.config!r} (known: {', '.join(PRETRAIN_CONFIG)})")
    pre_dir = p.run(key, "pretrain")
    pre = merge_overrides(merge_overrides(v.overrides, seed), {"train": {"max_steps": o.pretrain_steps}})
    fine = merge_overrides(merge_overrides(v.overrides, seed), {"train": {"max_steps": o.finetune_steps,
                                                        "init_from": str(pre_dir / "checkpoint.pt"),
                                                        "lr": v.finetune_lr}})
    return [as_bench(train_stage("pretrain", PRETRAIN_CONFIG[o.config], cache, reducer, pre_dir, pre),
                      f"pretrain-{key.tag}", data_deps),
            as_bench(train_stage("train", o.config, cache, reducer, p.run(key, "run"), fine),
                      f"train-{key.tag}", data_deps + (f"pretrain-{key.tag}",))]


def evaluate_stage(o: BenchmarkOptions, p: Paths, key: RunKey, split: str, tau: float, name: str,
                    out: Path, label: str) -> BenchStage:
    ckpt, cache = p.checkpoint(key), p.cache(key.teacher)

    def call(_flag) -> None:
        from langocc.pipeline.evaluate import EvaluateOptions, evaluate

        if split == "test" and not p.selection.is_file():
            raise DataError(f"{p.selection} is missing: the test scenes are evaluated only after the val "
                            "selection (run `langocc benchmark --stage val` first)")
        evaluate(EvaluateOptions(checkpoint=ckpt, cache_dir=cache, mcap_dir=p.mcap, out_dir=out,
                                 retrieval_dir=p.dataroot / "retrieval", split=split, tau=tau, device=o.device,
                                 every=o.eval_every, n_bev_pictures=1, method_name=label), progress=True)

    args = ["evaluate", "--checkpoint", str(ckpt), "--cache", str(cache), "--mcap", str(p.mcap), "--retrieval",
            str(p.dataroot / "retrieval"), "--split", split, "--tau", f"{tau:g}", "--device", o.device, "--every",
            str(o.eval_every), "--bev-pictures", "1", "--name", label, "--out", str(out)]
    return BenchStage(name, args, out / "eval.json", call, deps=(f"train-{key.tag}",))


def run_label(key: RunKey) -> str:
    return f"{key.variant} ({key.model.capitalize()}, {key.teacher} teacher, seed {key.seed})"


# ------------------------------------------------------------------------------------------------------ plans
def plan_val(opts: BenchmarkOptions) -> list[BenchStage]:
    """The data stages, every variant's training and val evaluation (the first seed, default teacher, Reduced)
    and the select stage."""
    o = opts.resolved()
    p = Paths(o.out)
    known = variants()
    unknown = [v for v in o.variants if v not in known]
    if unknown:
        raise ValueError(f"unknown variant {unknown[0]!r} (known: {', '.join(known)})")
    stages = data_stages(o, p)
    evals = []
    for name in o.variants:
        key = RunKey(name, seed=o.seeds[0])
        stages += training_stages(o, p, known[name], key)
        ev = evaluate_stage(o, p, key, "val", 0.1, f"evaluate-val-{name}", p.val_eval(name), run_label(key))
        stages.append(ev)
        evals.append(ev.name)
    stages.append(_select_stage(o, p, known, tuple(evals)))
    return stages


def _select_stage(o: BenchmarkOptions, p: Paths, known: dict, deps: tuple) -> BenchStage:
    table = [(n, known[n].title, str(p.val_eval(n) / "eval.json")) for n in o.variants]

    def call(_flag) -> None:
        from langocc.pipeline.benchmark_report import selection_markdown, write_selection

        sel = write_selection(p.selection, table, refuse_change=_test_evaluated(p))
        (p.out / "selection.md").write_text(selection_markdown(sel))

    args = ["benchmark-select", "--out", str(p.selection)] + [f"{n}={e}" for n, _, e in table]
    return BenchStage("select", args, p.selection, call, deps=deps, internal=True,
                      settings={"titles": [t for _, t, _ in table]})


def _test_evaluated(p: Paths) -> bool:
    """True when a test evaluation has started in ``p.out`` (its marker or its output folder exists)."""
    folder = p.out / "eval-test"
    return any((p.out / ".stages").glob("evaluate-test-*.json")) or (folder.is_dir() and any(folder.iterdir()))


def read_selection(out: Path) -> dict:
    """``DIR/selection.json``; a DataError when the val selection has not run."""
    path = Paths(out).selection
    if not path.is_file():
        raise DataError(f"{path} is missing: the test stage runs only after the val comparison has chosen the "
                        "recipe (run `langocc benchmark --stage val` first)")
    try:
        sel = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a readable selection ({exc.__class__.__name__})") from None
    if not isinstance(sel, dict) or "chosen" not in sel or "tau" not in sel:
        raise DataError(f"{path}: not a selection of langocc benchmark (no 'chosen' / 'tau')")
    return sel


def report_rows(o: BenchmarkOptions, selection: dict) -> list[tuple[str, RunKey, float]]:
    """(row, model, tau) of every test evaluation: the chosen recipe (every teacher x Full / Reduced x seed), then
    the random-weights and no-LiDAR rows (first seed, default teacher, Reduced: the val runs) at their own val
    tau."""
    chosen, taus = selection["chosen"], {r["variant"]: r["tau"] for r in selection.get("variants", [])}
    rows = [("ours", RunKey(chosen, t, m, s), float(selection["tau"]))
            for t in TEACHERS for m in MODELS for s in o.seeds]
    for row, name in (("random weights", RANDOM_WEIGHTS_ROW), ("no LiDAR in training", NO_LIDAR_ROW)):
        if name != chosen and name in o.variants:
            rows.append((row, RunKey(name, seed=o.seeds[0]), float(taus.get(name, 0.1))))
    return rows



def plan_test(opts: BenchmarkOptions, selection: Optional[dict] = None) -> list[BenchStage]:
    """The test stages: training the chosen recipe's other models, every test evaluation and the report. Reads
    ``DIR/selection.json`` (refused without it) unless ``selection`` is given."""
    o = opts.resolved()
    p = Paths(o.out)
    sel = read_selection(o.out) if selection is None else selection
    known = variants()
    if sel["chosen"] not in known:
        raise DataError(f"{p.selection}: chosen variant {sel['chosen']!r} is not one of {', '.join(known)}")
    val_names = {s.name for s in plan_val(o)}
    stages: list[BenchStage] = []
    evals = []
    for row, key, tau in report_rows(o, sel):
        for s in training_stages(o, p, known[key.variant], key):
            if s.name not in val_names and s.name not in {x.name for x in stages}:
                stages.append(s)
        ev = evaluate_stage(o, p, key, "test", tau, f"evaluate-test-{key.tag}", p.test_eval(key), run_label(key))
        stages.append(ev)
        evals.append((row, key, str(ev.output)))
    stages.append(_report_stage(o, p, evals))
    return stages



def _report_stage(o: BenchmarkOptions, p: Paths, evals: list) -> BenchStage:
    def call(_flag) -> None:
        from langocc.pipeline.benchmark_report import write_results

        write_results(p.results, read_selection(o.out), [(row, asdict(k), e) for row, k, e in evals],
                      command=command_line(o), options=options_dict(o))

    args = ["benchmark-report", "--out", str(p.results)] + [f"{k.tag}={e}" for _, k, e in evals]
    return BenchStage("report", args, p.results, call, deps=tuple(f"evaluate-test-{k.tag}" for _, k, _ in evals)
                      + ("select",), internal=True)


def command_line(o: BenchmarkOptions) -> str:
    flag = " --tiny" if o.tiny else " --small" if o.small else ""
    return f"langocc benchmark --out {o.out}{flag}"


def options_dict(o: BenchmarkOptions) -> dict:
    return {k: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
            for k, v in asdict(o).items()}


# ----------------------------------------------------------------------------------------------------- runner
def run_stages(out: Path, stages: list[BenchStage], report: BenchmarkReport, reran: set,
                runner: Callable[[Stage, list[str]], None], echo: Callable[[str], None], offset: int,
                total: int) -> None:
    for i, stage in enumerate(stages, start=offset + 1):
        stale = [d for d in stage.deps if d in reran]
        if not stale and stage_complete(out, stage):
            echo(f"[{i}/{total}] {stage.name}: complete, skipped ({stage.output})")
            report.skipped.append(stage.name)
            continue
        args = list(stage.args)
        if stage.trains:
            # inputs rebuilt in this call: start over; else an interrupted run with the same arguments resumes
            args.append("--overwrite" if stale else training_flag(out, stage))
            write_started(out, stage)
        shown = f"writes {stage.output}" if stage.internal else f"langocc {shlex.join(args)}"
        echo(f"[{i}/{total}] {stage.name}: {shown}")
        t0 = time.time()
        runner(stage, args)
        dt = time.time() - t0
        if not stage.output.exists():
            raise DataError(f"benchmark stage {stage.name} finished without writing {stage.output}")
        write_marker(out, stage, dt)
        reran.add(stage.name)
        report.ran.append(stage.name)
        report.seconds[stage.name] = round(dt, 1)
        echo(f"[{i}/{total}] {stage.name}: done in {dt:.0f} s")


STAGES = ("val", "test", "all")


def run_benchmark(opts: BenchmarkOptions, stage: str = "all",
                  runner: Callable[[Stage, list[str]], None] = call_stage,
                  echo: Callable[[str], None] = print) -> BenchmarkReport:
    """Run (or resume) the benchmark. ``stage``: ``val`` stops after the selection, ``test`` runs the test part
    (refused without ``DIR/selection.json``), ``all`` both."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
    o = opts.resolved()
    out = Path(o.out)
    p = Paths(out)
    if stage == "test":
        read_selection(out)
    out.mkdir(parents=True, exist_ok=True)
    report = BenchmarkReport(out=out, selection=p.selection)
    t_all = time.time()
    first = plan_val(o)
    reran: set = set()
    n_test = len(plan_test(o, read_selection(out))) if p.selection.is_file() and stage != "val" else 0
    run_stages(out, first, report, reran, runner, echo, 0, len(first) + n_test)
    if stage != "val":
        second = plan_test(o)  # planned from the selection just written
        run_stages(out, second, report, reran, runner, echo, len(first), len(first) + len(second))
        report.results_md = p.results
    write_json(out / "benchmark.json", {
        "command": command_line(o), "stage": stage, "options": options_dict(o), "ran": report.ran,
        "skipped": report.skipped, "seconds": report.seconds, "total_seconds": round(time.time() - t_all, 1),
        "selection": str(p.selection), "results_md": str(report.results_md) if report.results_md else None})
    return report
