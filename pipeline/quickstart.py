"""``langocc quickstart``: every stage on the bundled synthetic world, resumable stage by stage.

    synth -> ingest (--occ3d) -> extract-features (oracle) -> fit-reducer -> pretrain (LiDAR carving)
          -> train (rendering only, from the pretrain's weights; cpu config, reduced) -> evaluate

``pretrain`` is the stand-in for the supervised checkpoint the paper starts from, without labels: the config's
rendering loss plus a LiDAR space-carving BCE on the density (``loss.lidar_carving_weight``); ``train`` is LangOcc's
self-supervised training from those weights (``train.init_from``) at a low learning rate, as the paper fine-tunes
its checkpoint at 1e-4. ``init="none"`` trains from random weights in one stage instead (docs/training.md has both).

Each stage runs through its own ``langocc`` command (the same code path a user runs by hand) with outputs under
``OUT/``::

    OUT/dataroot/   OUT/mcap/   OUT/cache/   OUT/reducer.pt   OUT/pretrain/   OUT/run/   OUT/eval/   OUT/quickstart.json

A stage is skipped when its outputs are complete: its key output exists and ``OUT/.stages/<stage>.json`` (written
after the stage returned successfully) records the same arguments. Changing an option reruns that stage and every
stage after it. Each stage also resumes its own partial work (the stages' own resume logic; a training stage
gets ``--resume`` when it was interrupted with the same arguments, ``--overwrite`` when they changed).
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


CARVING_PRETRAIN_SETS = ("loss.lidar_carving_weight=1.0", "loss.carving_pixel_stride=2")
"""The ``pretrain`` stage's overrides of the config: its rendering loss plus LiDAR space carving of the density
(beams and the current cameras' rays every 2nd pixel); ``benchmarks/run_experiments.py --init lidar-carving``
pretrains its rows with the same."""
FINETUNE_LR = 3e-4
"""The ``train`` stage's learning rate from the pretrain's weights (docs/training.md, session 9)."""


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
    train_minutes: Optional[float] = None
    """Wall-clock budget of each training stage (None = the config's ``train.max_minutes``)."""
    init: str = "lidar-carving"
    """``lidar-carving``: a ``pretrain`` stage, then ``train`` from its weights (module docstring); ``none``: one
    ``train`` stage from random weights with the config's own schedule."""
    pretrain_steps: Optional[int] = 150
    finetune_steps: Optional[int] = 150
    finetune_lr: float = FINETUNE_LR
    """Steps of the two stages (None = the config's schedule) and the learning rate of ``train`` after a pretrain
    (docs/training.md, "Session 9": 3e-4 holds the geometry, 1e-3 drifts away from it)."""
    reducer_dim: int = 128
    """L' of the reducer (the paper: 128)."""
    reduced: bool = True
    """Train in the reduced space (the paper's Reduced model); False trains the Full model."""
    eval_every: int = 2
    """Evaluate every N-th validation keyframe (plus every keyframe of the retrieval benchmark)."""
    device: str = "cpu"
    workers: int = 2

    def resolved(self) -> "QuickstartOptions":
        if not self.tiny:
            return self
        return QuickstartOptions(out=self.out, tiny=True, scenes=2, frames=4, seed=self.seed, image_scale=0.1,
                                 config="tiny", train_minutes=self.train_minutes, reducer_dim=min(self.reducer_dim, 32),
                                 reduced=self.reduced, eval_every=1, device=self.device, workers=self.workers,
                                 init=self.init, pretrain_steps=None, finetune_steps=None,
                                 finetune_lr=self.finetune_lr)


@dataclass
class Stage:
    name: str
    args: list[str]
    output: Path
    """The stage is complete when this exists (and the recorded arguments match)."""
    trains: bool = False
    """A ``langocc train`` stage: rerun after an interruption with the same arguments it gets ``--resume``, with
    others ``--overwrite`` (its ``--out`` may hold the partial run; :func:`training_flag`)."""


@dataclass
class QuickstartReport:
    out: Path
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    eval_json: Optional[Path] = None
    results_md: Optional[Path] = None


def _model_image_size(config: str) -> str:
    from langocc.config import load_config

    h, w = load_config(config).model.image_size
    return f"{h}x{w}"


def plan(opts: QuickstartOptions) -> list[Stage]:
    """The stages with their exact ``langocc`` arguments."""
    o = opts.resolved()
    out = Path(o.out)
    dataroot, mcap, cache = out / "dataroot", out / "mcap", out / "cache"
    reducer, pre, run, ev = out / "reducer.pt", out / "pretrain", out / "run", out / "eval"
    if o.init not in ("lidar-carving", "none"):
        raise ValueError(f"init must be lidar-carving or none, got {o.init!r}")

    def train_args(dest: Path, steps: Optional[int], *sets: str) -> list[str]:
        args = ["train", "--cache", str(cache), "--config", o.config, "--out", str(dest)]
        if o.reduced:
            args += ["--reducer", str(reducer)]
        if o.train_minutes is not None:
            args += ["--set", f"train.max_minutes={o.train_minutes}"]
        if steps is not None:
            args += ["--set", f"train.max_steps={steps}"]
        for kv in sets:
            args += ["--set", kv]
        return args

    training = [Stage("train", train_args(run, None), run / "checkpoint.pt", trains=True)]
    if o.init == "lidar-carving":
        training = [
            Stage("pretrain", train_args(pre, o.pretrain_steps, *CARVING_PRETRAIN_SETS), pre / "checkpoint.pt",
                  trains=True),
            Stage("train", train_args(run, o.finetune_steps, f"train.init_from={pre / 'checkpoint.pt'}",
                                      f"train.lr={o.finetune_lr}"), run / "checkpoint.pt", trains=True),
        ]
    stages = [
        Stage("synth", ["synth", "--out", str(dataroot), "--scenes", str(o.scenes), "--frames", str(o.frames),
                        "--seed", str(o.seed), "--image-scale", str(o.image_scale), "--workers", str(o.workers)],
              dataroot / "splits.json"),
        Stage("ingest", ["ingest", "--dataroot", str(dataroot), "--version", "v1.0-synth", "--occ3d",
                         str(dataroot / "gts"), "--out", str(mcap)], mcap / "manifest.json"),
        Stage("extract-features", ["extract-features", "--mcap", str(mcap), "--out", str(cache), "--teacher", "oracle",
                                   "--image-size", _model_image_size(o.config), "--device", o.device],
              cache / "manifest.json"),
        Stage("fit-reducer", ["fit-reducer", "--cache", str(cache), "--dim", str(o.reducer_dim), "--out", str(reducer)],
              reducer),
        *training,
        Stage("evaluate", ["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--cache", str(cache), "--mcap",
                           str(mcap), "--retrieval", str(dataroot / "retrieval"), "--split", "val", "--device",
                           o.device, "--every", str(o.eval_every), "--out", str(ev)], ev / "eval.json"),
    ]
    return stages


def _args_hash(args: list[str]) -> str:
    return hashlib.sha256(json.dumps(args).encode()).hexdigest()[:16]


def _marker(out: Path, stage: Stage) -> Path:
    return Path(out) / ".stages" / f"{stage.name}.json"


def stage_complete(out: Path, stage: Stage) -> bool:
    """True when the stage's output exists and its marker records the same arguments."""
    m = _marker(out, stage)
    if not (stage.output.exists() and m.is_file()):
        return False
    try:
        return json.loads(m.read_text()).get("args_hash") == _args_hash(stage.args)
    except (OSError, ValueError):
        return False


def _started_marker(out: Path, stage: Stage) -> Path:
    return Path(out) / ".stages" / f"{stage.name}.started.json"


def training_flag(out: Path, stage: Stage) -> str:
    """``--resume`` when the stage's last start had the same arguments (its partial run continues where it
    stopped), else ``--overwrite`` (the options changed: the old run in its ``--out`` is replaced)."""
    m = _started_marker(out, stage)
    try:
        same = m.is_file() and json.loads(m.read_text()).get("args_hash") == _args_hash(stage.args)
    except (OSError, ValueError):
        same = False
    return "--resume" if same else "--overwrite"


def _write_json(path: Path, obj: dict) -> None:
    """``obj`` as JSON at ``path``, written to a temporary name and renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def _write_started(out: Path, stage: Stage) -> None:
    _write_json(_started_marker(out, stage), {"stage": stage.name, "args_hash": _args_hash(stage.args)})


def _write_marker(out: Path, stage: Stage, seconds: float) -> None:
    _write_json(_marker(out, stage), {"stage": stage.name, "args": stage.args, "args_hash": _args_hash(stage.args),
                                      "seconds": round(seconds, 1),
                                      "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})


def run_langocc(args: list[str]) -> None:
    """Run one ``langocc`` command in this process (its errors propagate as exceptions)."""
    from langocc.cli.main import cli

    cli.main(args=list(args), prog_name="langocc", standalone_mode=False)


def run_quickstart(opts: QuickstartOptions, runner: Callable[[list[str]], None] = run_langocc,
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
            args.append(training_flag(out, stage))
            _write_started(out, stage)
        echo(f"[{i}/{len(stages)}] {stage.name}: langocc {' '.join(args)}")
        t0 = time.time()
        runner(args)
        dt = time.time() - t0
        if not stage.output.exists():
            from langocc.errors import DataError

            raise DataError(f"quickstart stage {stage.name} finished without writing {stage.output}")
        _write_marker(out, stage, dt)
        report.ran.append(stage.name)
        report.seconds[stage.name] = round(dt, 1)
        echo(f"[{i}/{len(stages)}] {stage.name}: done in {dt:.0f} s")
    report.eval_json = out / "eval" / "eval.json"
    report.results_md = out / "eval" / "results.md"
    summary = {"options": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(opts.resolved()).items()},
               "ran": report.ran, "skipped": report.skipped, "seconds": report.seconds,
               "total_seconds": round(time.time() - t_all, 1), "eval_json": str(report.eval_json),
               "results_md": str(report.results_md)}
    _write_json(out / "quickstart.json", summary)
    return report
