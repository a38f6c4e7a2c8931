"""``langocc quickstart``: every stage on the bundled synthetic world, resumable stage by stage.

    synth -> ingest (--occ3d) -> extract-features (oracle) -> fit-reducer -> pretrain (LiDAR carving)
          -> train (rendering only, from the pretrain's weights; cpu config, reduced) -> evaluate

``pretrain`` is the stand-in for the supervised checkpoint the paper starts from, without labels: the LiDAR-assisted
preset ``cpu-lidar-pretrain`` (the ``cpu`` preset's rendering loss plus a LiDAR space-carving BCE on the density,
``loss.lidar_carving_weight``), so this recipe uses LiDAR at training time (never at test time); ``train`` is LangOcc's self-supervised rendering training from those
weights (``train.init_from``) at a low learning rate, as the paper fine-tunes its checkpoint. ``init="none"``
trains from random weights in one stage instead, with no LiDAR loss. Budgets are steps, never minutes: the same
command gives the same figures on a busy machine.

Each stage calls its pipeline function directly (the one its ``langocc`` command calls) and prints the equivalent
command, so a user can rerun any stage by hand. Outputs under ``OUT/``::

    OUT/dataroot/   OUT/mcap/   OUT/cache/   OUT/reducer.pt   OUT/pretrain/   OUT/run/   OUT/eval/   OUT/quickstart.json

A stage is skipped when its outputs are complete: its key output exists and ``OUT/.stages/<stage>.json`` (written
after the stage returned successfully) records the same arguments. Changing an option reruns that stage and every
stage after it. Each stage also resumes its own partial work (a training stage continues with ``--resume`` when
it was interrupted with the same arguments and starts over with ``--overwrite`` when they changed).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

log = logging.getLogger(__name__)


PRETRAIN_CONFIG = {"cpu": "cpu-lidar-pretrain", "tiny": "tiny-lidar-pretrain"}
"""The LiDAR-assisted preset of the ``pretrain`` stage for each training preset: the same config plus LiDAR space
carving of the density (``loss.lidar_carving_weight``, beams and the current cameras' rays every 2nd pixel)."""
FINETUNE_LR = 3e-4
"""The ``train`` stage's learning rate from the pretrain's weights (3e-4 keeps the pretrain's geometry; 1e-3
drifts away from it: docs/training.md)."""


@dataclass
class QuickstartOptions:
    """The quickstart world and budgets (defaults: <= 15 minutes on 2 CPU cores)."""

    out: Path
    tiny: bool = False
    """A 2-scene x 4-keyframe world and the ``tiny`` config: the CI version (about 2 minutes)."""
    scenes: int = 6
    frames: int = 20
    seed: int = 0
    image_scale: float = 0.25
    config: str = "cpu"
    init: str = "lidar-carving"
    """``lidar-carving``: a ``pretrain`` stage, then ``train`` from its weights (module docstring); ``none``: one
    ``train`` stage from random weights with the config's own schedule."""
    pretrain_steps: Optional[int] = 150
    finetune_steps: Optional[int] = 150
    finetune_lr: float = FINETUNE_LR
    """Steps of the two stages (None = the config's schedule) and the learning rate of ``train`` after a
    pretrain."""
    reducer_dim: int = 128
    """L' of the reducer (the paper: 128)."""
    reduced: bool = True
    """Train in the reduced space (the paper's Reduced model); False trains the Full model."""
    eval_every: int = 2
    """Evaluate every N-th validation keyframe (plus every keyframe of the retrieval benchmark)."""
    tau: float = 0.3
    """Density threshold of the evaluation: the one the pre-registered benchmark's val selection chose for the
    ``cpu`` preset's recipe (V8, docs/results.md), not read off the quickstart's own held-out scenes."""
    device: str = "cpu"
    workers: int = 2

    def resolved(self) -> "QuickstartOptions":
        if not self.tiny:
            return self
        return QuickstartOptions(out=self.out, tiny=True, scenes=2, frames=4, seed=self.seed, image_scale=0.1,
                                 config="tiny", reducer_dim=min(self.reducer_dim, 32), reduced=self.reduced,
                                 eval_every=1, tau=self.tau, device=self.device, workers=self.workers,
                                 init=self.init,
                                 pretrain_steps=None, finetune_steps=None, finetune_lr=self.finetune_lr)


@dataclass
class Stage:
    name: str
    args: list[str]
    """The equivalent ``langocc`` command line (printed, and hashed to tell whether the stage is complete)."""
    output: Path
    """The stage is complete when this exists (and the recorded arguments match)."""
    call: Callable[[Optional[str]], None]
    """Runs the stage through its pipeline function; gets the training flag (``--resume`` / ``--overwrite``) of a
    training stage, None otherwise."""
    trains: bool = False
    """A training stage: rerun after an interruption with the same arguments it resumes, with others it starts
    over (its output folder may hold the partial run; :func:`training_flag`)."""
    settings: dict = field(default_factory=dict)
    """What the arguments do not show but the output depends on (a training stage: its whole resolved config, so
    an edited preset reruns it); hashed with ``args``."""


@dataclass
class StageReport:
    """What a staged run did: the stages it ran and skipped (completed earlier) and seconds per stage run."""

    out: Path
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class QuickstartReport(StageReport):
    eval_json: Optional[Path] = None
    results_md: Optional[Path] = None


def _flatten(overrides: dict, prefix: str = "") -> list[str]:
    """``{"train": {"lr": 3e-4}}`` -> ``["train.lr=0.0003"]`` (the ``--set`` form of the same overrides)."""
    out = []
    for k, v in overrides.items():
        key = f"{prefix}{k}"
        out += _flatten(v, key + ".") if isinstance(v, dict) else [f"{key}={v}"]
    return out


def merge_overrides(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = merge_overrides(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _synth_stage(o: QuickstartOptions, dataroot: Path) -> Stage:
    def call(_flag) -> None:
        from langocc.pipeline.synth import SynthConfig, generate_dataroot

        cfg = SynthConfig(scenes=o.scenes, frames=o.frames, seed=o.seed, image_scale=o.image_scale,
                          workers=o.workers)
        cfg.validate()
        generate_dataroot(cfg, dataroot, progress=True)

    args = ["synth", "--out", str(dataroot), "--scenes", str(o.scenes), "--frames", str(o.frames), "--seed",
            str(o.seed), "--image-scale", str(o.image_scale), "--workers", str(o.workers)]
    return Stage("synth", args, dataroot / "splits.json", call)


def ingest_stage(dataroot: Path, mcap: Path) -> Stage:
    def call(_flag) -> None:
        from tqdm import tqdm

        from langocc.pipeline.ingest import Ingest, IngestConfig

        stage = Ingest(IngestConfig(dataroot=str(dataroot), version="v1.0-synth", out_dir=str(mcap),
                                    occ3d_dir=str(dataroot / "gts")))
        with tqdm(total=len(stage.selected_scenes()), unit="scene", desc="ingest", disable=None) as bar:
            stage.run(on_scene=lambda _result: bar.update(1))

    args = ["ingest", "--dataroot", str(dataroot), "--version", "v1.0-synth", "--occ3d", str(dataroot / "gts"),
            "--out", str(mcap)]
    return Stage("ingest", args, mcap / "manifest.json", call)


def _extract_stage(o: QuickstartOptions, mcap: Path, cache: Path) -> Stage:
    from langocc.config import load_config

    h, w = load_config(o.config).model.image_size

    def call(_flag) -> None:
        from tqdm import tqdm

        from langocc.pipeline.extract_features import ExtractConfig, run_extraction

        cfg = ExtractConfig(mcap_dir=str(mcap), out_dir=str(cache), teacher="oracle",
                            teacher_options={"device": o.device}, image_size=(h, w))
        with tqdm(unit="img", desc="extract-features", disable=None) as bar:
            run_extraction(cfg, on_images=bar.update)

    args = ["extract-features", "--mcap", str(mcap), "--out", str(cache), "--teacher", "oracle", "--image-size",
            f"{h}x{w}", "--device", o.device]
    return Stage("extract-features", args, cache / "manifest.json", call)


def reducer_stage(o: QuickstartOptions, cache: Path, reducer: Path) -> Stage:
    def call(_flag) -> None:
        from langocc.pipeline.fit_reducer import FitReducerConfig, run_fit_reducer

        run_fit_reducer(FitReducerConfig(cache_dir=str(cache), out=str(reducer), dim=o.reducer_dim))

    args = ["fit-reducer", "--cache", str(cache), "--dim", str(o.reducer_dim), "--out", str(reducer)]
    return Stage("fit-reducer", args, reducer, call)


def train_stage(name: str, config: str, cache: Path, reducer: Optional[Path], dest: Path, overrides: dict) -> Stage:
    def call(flag) -> None:
        from langocc.config import load_config
        from langocc.pipeline.train.run import train_from_cache

        train_from_cache(load_config(config, overrides), cache, dest, reducer_path=reducer,
                         resume=flag == "--resume", overwrite=flag == "--overwrite", progress=True)

    from langocc.config import config_to_dict, load_config

    args = ["train", "--cache", str(cache), "--config", config, "--out", str(dest)]
    if reducer is not None:
        args += ["--reducer", str(reducer)]
    for kv in _flatten(overrides):
        args += ["--set", kv]
    return Stage(name, args, dest / "checkpoint.pt", call, trains=True,
                 settings=config_to_dict(load_config(config, overrides)))


def _evaluate_stage(o: QuickstartOptions, run: Path, cache: Path, mcap: Path, dataroot: Path, ev: Path) -> Stage:
    def call(_flag) -> None:
        from langocc.pipeline.evaluate import EvaluateOptions, evaluate

        evaluate(EvaluateOptions(checkpoint=run / "checkpoint.pt", cache_dir=cache, mcap_dir=mcap, out_dir=ev,
                                 retrieval_dir=dataroot / "retrieval", split="val", tau=o.tau, device=o.device,
                                 every=o.eval_every), progress=True)

    args = ["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--cache", str(cache), "--mcap", str(mcap),
            "--retrieval", str(dataroot / "retrieval"), "--split", "val", "--tau", f"{o.tau:g}", "--device",
            o.device, "--every", str(o.eval_every), "--out", str(ev)]
    return Stage("evaluate", args, ev / "eval.json", call)


def plan(opts: QuickstartOptions) -> list[Stage]:
    """The stages, each with its pipeline call and its equivalent ``langocc`` arguments."""
    o = opts.resolved()
    out = Path(o.out)
    dataroot, mcap, cache = out / "dataroot", out / "mcap", out / "cache"
    reducer, pre, run, ev = out / "reducer.pt", out / "pretrain", out / "run", out / "eval"
    if o.init not in ("lidar-carving", "none"):
        raise ValueError(f"init must be lidar-carving or none, got {o.init!r}")
    red = reducer if o.reduced else None

    def steps(n: Optional[int]) -> dict:
        return {} if n is None else {"train": {"max_steps": n}}

    training = [train_stage("train", o.config, cache, red, run, {})]
    if o.init == "lidar-carving":
        if o.config not in PRETRAIN_CONFIG:
            raise ValueError(f"no LiDAR-assisted pretrain preset for config {o.config!r} "
                             f"(known: {', '.join(PRETRAIN_CONFIG)})")
        finetune = merge_overrides(steps(o.finetune_steps), {"train": {"init_from": str(pre / "checkpoint.pt"),
                                                              "lr": o.finetune_lr}})
        training = [train_stage("pretrain", PRETRAIN_CONFIG[o.config], cache, red, pre, steps(o.pretrain_steps)),
                    train_stage("train", o.config, cache, red, run, finetune)]
    return [_synth_stage(o, dataroot), ingest_stage(dataroot, mcap), _extract_stage(o, mcap, cache),
            reducer_stage(o, cache, reducer), *training, _evaluate_stage(o, run, cache, mcap, dataroot, ev)]


def _args_hash(stage: Stage) -> str:
    key = stage.args if not stage.settings else [stage.args, stage.settings]
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _marker(out: Path, stage: Stage) -> Path:
    return Path(out) / ".stages" / f"{stage.name}.json"


def stage_complete(out: Path, stage: Stage) -> bool:
    """True when the stage's output exists and its marker records the same arguments."""
    m = _marker(out, stage)
    if not (stage.output.exists() and m.is_file()):
        return False
    try:
        return json.loads(m.read_text()).get("args_hash") == _args_hash(stage)
    except (OSError, ValueError):
        return False


def _started_marker(out: Path, stage: Stage) -> Path:
    return Path(out) / ".stages" / f"{stage.name}.started.json"


def training_flag(out: Path, stage: Stage) -> str:
    """``--resume`` when the stage's last start had the same arguments (its partial run continues where it
    stopped), else ``--overwrite`` (the options changed: the old run in its ``--out`` is replaced). Used for the
    first stage that reruns; a training stage after a stage that reran in the same call always starts over."""
    m = _started_marker(out, stage)
    try:
        same = m.is_file() and json.loads(m.read_text()).get("args_hash") == _args_hash(stage)
    except (OSError, ValueError):
        same = False
    return "--resume" if same else "--overwrite"


def write_json(path: Path, obj: dict) -> None:
    """``obj`` as JSON at ``path``, written to a temporary name and renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def write_started(out: Path, stage: Stage) -> None:
    write_json(_started_marker(out, stage), {"stage": stage.name, "args_hash": _args_hash(stage)})


def write_marker(out: Path, stage: Stage, seconds: float) -> None:
    write_json(_marker(out, stage), {"stage": stage.name, "args": stage.args, "args_hash": _args_hash(stage),
                                      "seconds": round(seconds, 1),
                                      "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})


def call_stage(stage: Stage, args: list[str]) -> None:
    """Run one stage through its pipeline function (``args[-1]`` is a training stage's flag)."""
    stage.call(args[-1] if stage.trains else None)


def run_quickstart(opts: QuickstartOptions, runner: Callable[[Stage, list[str]], None] = call_stage,
                   echo: Callable[[str], None] = print) -> QuickstartReport:
    """Run (or resume) every stage; returns what ran, what was skipped and where the results are."""
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    stages = plan(opts)
    report = QuickstartReport(out=out)
    rerun_rest = False
    t_all = time.time()
    for i, stage in enumerate(stages, start=1):
        if not rerun_rest and stage_complete(out, stage):
            echo(f"[{i}/{len(stages)}] {stage.name}: complete, skipped ({stage.output})")
            report.skipped.append(stage.name)
            continue
        rerun_rest = True  # later stages depend on this one's outputs
        args = list(stage.args)
        if stage.trains:
            # a stage whose inputs were rebuilt in this run starts over; only an interrupted one resumes
            args.append("--overwrite" if report.ran else training_flag(out, stage))
            write_started(out, stage)
        echo(f"[{i}/{len(stages)}] {stage.name}: langocc {' '.join(args)}")
        t0 = time.time()
        runner(stage, args)
        dt = time.time() - t0
        if not stage.output.exists():
            from langocc.errors import DataError

            raise DataError(f"quickstart stage {stage.name} finished without writing {stage.output}")
        write_marker(out, stage, dt)
        report.ran.append(stage.name)
        report.seconds[stage.name] = round(dt, 1)
        echo(f"[{i}/{len(stages)}] {stage.name}: done in {dt:.0f} s")
    report.eval_json = out / "eval" / "eval.json"
    report.results_md = out / "eval" / "results.md"
    summary = {"options": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(opts.resolved()).items()},
               "ran": report.ran, "skipped": report.skipped, "seconds": report.seconds,
               "total_seconds": round(time.time() - t_all, 1), "eval_json": str(report.eval_json),
               "results_md": str(report.results_md)}
    write_json(out / "quickstart.json", summary)
    return report
