"""``langocc benchmark --stage ablations``: the paper's ablations on the chosen recipe, on val (docs/benchmark.md,
"The ablations").

Each ablation changes one thing of the recipe the val selection chose (``DIR/selection.json``), with the
benchmark's budget, seed 0 and the default teacher:

    loss       mse | cosine | cos_guided_mse                      (Reduced, L' = 128)
    horizon    0 | 4 | 8 | 12 keyframes                           (Reduced)
    L'         16 | 32 | 64 | 128 | full (L = 384)                (one reducer per L', fitted on the vocabulary)
    rendering  features | rgb (the paper's RGB head, L1), each with the LiDAR-carving pretrain and with no LiDAR
               in training (grid rays, no pretrain, one rendering-only stage)

A row whose resolved configuration, model size and initialisation equal a run that exists in the benchmark's plan
is that run (no second training): the chosen recipe's val run, and its seed-0 Full model of the test stage. Every
row is evaluated on val and read as the val table is (IoU and mIoU at the row's own best val tau). The ablations
choose nothing and read no test scene; they run after the selection and are refused without it.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from langocc.pipeline.benchmark import (
    BenchmarkOptions,
    BenchmarkReport,
    BenchStage,
    Paths,
    RunKey,
    Variant,
    as_bench,
    command_line,
    evaluate_stage,
    options_dict,
    plan_val,
    read_selection,
    reducer_name,
    run_label,
    run_stages,
    training_stages,
    variants,
)
from langocc.pipeline.quickstart import call_stage, merge_overrides, reducer_stage, write_json

ABLATIONS_MD, ABLATIONS_JSON, ABLATIONS_PNG = "ablations.md", "ablations.json", "ablations.png"
RGB = {"model": {"rgb_head": True}, "loss": {"name": "rgb_l1"}}
NO_LIDAR = {"data": {"ray_source": "grid"}}
LOSSES = {
    "mse": {"loss": {"name": "mse", "normalize_pred": False}, "model": {"unit_features": True}},
    "cosine": {"loss": {"name": "cosine", "normalize_pred": True}, "model": {"unit_features": False}},
    "cos_guided_mse": {"loss": {"name": "cos_guided_mse", "normalize_pred": True}, "model": {"unit_features": False}},
}
"""The loss rows: MSE on the unit-bounded voxel features (the ``cpu`` preset's), and the paper's two losses on
L2-normalised predictions (as V7)."""
HORIZONS = (0, 4, 8, 12)
DIMS = (16, 32, 64, 128, None)
"""L' of each row; None = Full (the teacher's L)."""

PAPER = {
    "loss": {"mse": (50.29, 9.41, 20.1), "cosine": (49.88, 9.89, 22.6), "cos_guided_mse": (51.59, 10.71, 22.7)},
    "horizon": {"0": (15.78, 2.88, 9.8), "4": (40.85, 8.46, 20.0), "8": (49.71, 9.95, 22.6),
                "12": (51.59, 10.71, 22.7)},
    "L'": {"16": (50.00, 7.52, 10.6), "32": (50.18, 10.86, 11.2), "64": (51.02, 11.18, 17.1),
           "128": (51.76, 11.84, 18.2), "full": (51.59, 10.71, 22.7)},
    "rendering": {"features": (51.59, None, None), "rgb": (39.96, None, None)},
}
"""The paper's ablation tables (IoU, mIoU, mAP (v) in %, Occ3D-nuScenes / POP-3D val, Full unless the row is an
L'; L' full is 512 there)."""


@dataclass(frozen=True)
class Ablation:
    """One row: ``group`` / ``value``, the recipe it trains and the model it evaluates."""

    group: str
    value: str
    variant: Variant
    key: RunKey
    reducer_dim: Optional[int] = None
    """L' of a Reduced row's reducer, None: the benchmark's own (``BenchmarkOptions.reducer_dim``)."""


def _row(o: BenchmarkOptions, chosen: Variant, group: str, value: str, over: dict,
         pretrain: Optional[bool] = None, model: str = "reduced", dim: Optional[int] = None) -> Ablation:
    """The row's variant and model key (``pretrain`` None: as the chosen recipe): the chosen recipe's own run when
    nothing differs from it."""
    from langocc.config import config_to_dict, load_config

    pretrain = chosen.pretrain if pretrain is None else pretrain
    merged = merge_overrides(chosen.overrides, over)
    same = (config_to_dict(load_config(o.config, merged)) == config_to_dict(load_config(o.config, chosen.overrides))
            and pretrain == chosen.pretrain and dim in (None, o.reducer_dim))
    if same:
        return Ablation(group, value, chosen, RunKey(chosen.name, model=model, seed=o.seeds[0]))
    name = f"{chosen.name}-{group.replace(chr(39), '')}-{value}".replace("_", "-")
    v = Variant(name, f"{chosen.name} with {group} {value}", merged, pretrain=pretrain, finetune_lr=chosen.finetune_lr)
    return Ablation(group, value, v, RunKey(name, model=model, seed=o.seeds[0]), dim)


def ablations(opts: BenchmarkOptions, chosen: str) -> list[Ablation]:
    """The pre-registered rows (module docstring) on the chosen variant."""
    o = opts.resolved()
    c = variants()[chosen]
    rows = [_row(o, c, "loss", k, over) for k, over in LOSSES.items()]
    rows += [_row(o, c, "horizon", str(h), {"data": {"horizon": h}}) for h in HORIZONS]
    rows += [_row(o, c, "L'", "full", {}, model="full") if d is None else _row(o, c, "L'", str(d), {}, dim=d)
             for d in DIMS]
    rows += [_row(o, c, "rendering", "features", {}), _row(o, c, "rendering", "rgb", RGB),
             _row(o, c, "rendering", "features-no-lidar", NO_LIDAR, pretrain=False),
             _row(o, c, "rendering", "rgb-no-lidar", merge_overrides(RGB, NO_LIDAR), pretrain=False)]
    return rows


def plan_ablations(opts: BenchmarkOptions, selection: Optional[dict] = None) -> list[BenchStage]:
    """The extra reducers, every row's training (those not in the benchmark's plan), its val evaluation and the
    ablation report. Reads ``DIR/selection.json`` (refused without it) unless ``selection`` is given."""
    o = opts.resolved()
    p = Paths(o.out)
    sel = read_selection(o.out) if selection is None else selection
    rows = ablations(o, sel["chosen"])
    stages: list[BenchStage] = []
    for d in sorted({a.reducer_dim for a in rows if a.reducer_dim is not None}):
        od = dataclasses.replace(o, reducer_dim=d)
        stages.append(as_bench(reducer_stage(od, p.cache("default"), p.reducer("default", d)),
                                reducer_name("default", d), ("extract-default",)))
    names = {s.name for s in stages}
    evals, by_key = [], {}
    for a in rows:
        if a.key not in by_key:
            for s in training_stages(o, p, a.variant, a.key, reducer_dim=a.reducer_dim):
                if s.name not in names:
                    stages.append(s)
                    names.add(s.name)
            if a.key == RunKey(sel["chosen"], seed=o.seeds[0]):  # the val run: its evaluation of the val table
                ev = evaluate_stage(o, p, a.key, "val", 0.1, f"evaluate-val-{a.key.variant}",
                                    p.val_eval(a.key.variant), run_label(a.key))
            else:
                ev = evaluate_stage(o, p, a.key, "val", 0.1, f"evaluate-ablation-{a.key.tag}",
                                    p.out / "eval-val-ablations" / a.key.tag, run_label(a.key))
            stages.append(ev)
            by_key[a.key] = ev
        evals.append((a, by_key[a.key]))
    stages.append(_report_stage(p, evals))
    return stages


def _report_stage(p: Paths, evals: list) -> BenchStage:
    table = [(a.group, a.value, a.key.tag, str(ev.output)) for a, ev in evals]

    def call(_flag) -> None:
        from langocc.pipeline.benchmark_ablations_report import write_ablations

        write_ablations(p.out / ABLATIONS_MD, p.out / ABLATIONS_JSON, p.out / ABLATIONS_PNG, table, PAPER)

    args = ["benchmark-ablations", "--out", str(p.out / ABLATIONS_MD)] + [f"{t}={e}" for _, _, t, e in table]
    return BenchStage("ablations-report", args, p.out / ABLATIONS_MD, call,
                      deps=tuple(ev.name for _, ev in evals), internal=True)


def run_ablations(opts: BenchmarkOptions, runner: Callable = call_stage, echo: Callable[[str], None] = print
                  ) -> BenchmarkReport:
    """Run (or resume) the ablations: the val plan first (its complete stages are skipped), then
    :func:`plan_ablations`. Refused without ``DIR/selection.json``."""
    o = opts.resolved()
    out = Path(o.out)
    read_selection(out)
    report = BenchmarkReport(out=out, selection=Paths(out).selection)
    t_all = time.time()
    first, second = plan_val(o), plan_ablations(o)
    reran: set = set()
    run_stages(out, first, report, reran, runner, echo, 0, len(first) + len(second))
    run_stages(out, second, report, reran, runner, echo, len(first), len(first) + len(second))
    report.results_md = out / ABLATIONS_MD
    write_json(out / "ablations-run.json", {
        "command": command_line(o) + " --stage ablations", "options": options_dict(o), "ran": report.ran,
        "skipped": report.skipped, "seconds": report.seconds, "total_seconds": round(time.time() - t_all, 1),
        "results_md": str(report.results_md)})
    return report
