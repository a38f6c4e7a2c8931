"""The tables of the budget benchmark (docs/benchmark-budget.md, docs/results-budget.md) from its runs' eval.json files.

    python benchmarks/budget_report.py --dir out/budget [--out out/budget/results.md]

DIR holds eval-val/<run>/eval.json and eval-test/<run>/eval.json of the registered runs (P1200-reduced-s0, V8-s0,
P1200-full-s0, P1200-reduced-s1; a run without its test evaluation is left out). The tables are
:func:`langocc.pipeline.benchmark_report.results_markdown`'s, plus the paired difference of P1200 Reduced to V8 over
the resampled test scenes and, per run, the teacher-on-LiDAR-voxels row and the ground-truth-geometry diagnostic.
"""
import argparse
from pathlib import Path

from langocc.pipeline.benchmark_report import (Row, geometric_iou, mean_iou, paired_difference_text, read_eval,
                                               results_markdown, val_row)
from langocc.pipeline.eval_report import pct
from results_tables import write_text  # beside this script: atomic write
ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--dir", required=True, type=Path)
ap.add_argument("--out", type=Path)
args = ap.parse_args()
D = args.dir
RUNS = [("P1200-reduced-s0", "P1200", "reduced", 0), ("V8-s0", "V8", "reduced", 0),
        ("P1200-full-s0", "P1200", "full", 0), ("P1200-reduced-s1", "P1200", "reduced", 1)]
TITLES = {"P1200": "LiDAR-carving pretrain alone, 1200 steps, model.lift_norm", "V8": "150 + 150 steps (the quickstart's recipe)"}
done = [r for r in RUNS if (D / "eval-test" / r[0] / "eval.json").is_file()]
rows = [val_row(f"{v} {m} s{s}", TITLES[v], read_eval(D / "eval-val" / n / "eval.json")) for n, v, m, s in done]
sel = {"rule": "pre-registered (docs/benchmark-budget.md): P1200 is ours; each run at the tau of its own val sweep's best IoU",
       "variants": rows, "chosen": "P1200", "tau": rows[0]["tau"]}
evals = [("ours" if v == "P1200" else "150 + 150 steps", {"variant": v, "teacher": "default", "model": m, "seed": s},
          read_eval(D / "eval-test" / n / "eval.json")) for n, v, m, s in done]
opts = {"world_seed": 2512, "train_scenes": 12, "val_scenes": 5, "test_scenes": 6, "frames": 20, "pretrain_steps": 1200,
        "finetune_steps": 0, "seeds": sorted({s for *_, s in done})}
md = results_markdown(sel, evals, command="the commands of docs/benchmark-budget.md", options=opts)
# paired: P1200 Reduced (its seeds) minus V8, on the same resampled test scenes
scenes = sorted({k["scene"] for _, _, d in evals for k in d.get("occupancy_per_keyframe") or []}
                | {q["scene"] for _, _, d in evals for q in (d.get("retrieval") or {}).get("per_query") or []})
n = len(scenes)
ours = [d for (row, k, d) in evals if row == "ours" and k["model"] == "reduced"]
v8 = [d for (row, k, d) in evals if row != "ours"]
extra = ["## Test: P1200 (Reduced) minus the 150 + 150 recipe (V8), paired over the test scenes", ""]
if ours and v8:
    a, b = Row(ours, scenes), Row(v8, scenes)
    extra.append(f"IoU {paired_difference_text(a.occ(geometric_iou), b.occ(geometric_iou), n)}, mIoU {paired_difference_text(a.occ(mean_iou), b.occ(mean_iou), n, 2)}, "
                 f"mAP (v) {paired_difference_text(a.map_v(), b.map_v(), n)}")
extra += ["", "## Test: the teacher on the LiDAR voxels and ours at the ground-truth geometry (per run)", "",
          "| run | teacher on LiDAR voxels: IoU / mIoU / car (C+L at test) | ours at GT geometry: mIoU / car (diagnostic) | occupied recall car / manmade / vegetation |",
          "|---|---|---|---|"]
for (nme, *_), (_, _, d) in zip(done, evals):
    t, g, o = d["baseline_teacher_projection_occupancy"], d["diagnostic_gt_geometry"], d["occupancy"]
    rec = o.get("occupied_recall") or {}
    extra.append(f"| {nme} | {pct(t['geometric_iou'], 2)} / {pct(t['miou'], 2)} / {pct(t['per_class_iou'].get('car'))} | "
                 f"{pct(g['miou'], 2)} / {pct(g['per_class_iou'].get('car'))} | "
                 f"{' / '.join(pct(rec.get(c), 0) for c in ('car', 'manmade', 'vegetation'))} |")
out = md + "\n" + "\n".join(extra) + "\n"
write_text(args.out or D / "results.md", out)
print(out)
