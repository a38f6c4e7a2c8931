"""The ablation tables and picture of ``langocc benchmark --stage ablations``, from each row's val ``eval.json``.

Each row is read as the val table of the selection is (:func:`langocc.pipeline.benchmark_report.val_row`): tau =
the row's sweep threshold of highest val geometric IoU, IoU and mIoU at that tau, retrieval mAP and mAP (v). The
paper's figures of the same ablation stand beside them (Occ3D-nuScenes and POP-3D, Full unless the row is an L').
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from langocc.pipeline.benchmark_report import read_eval, val_row
from langocc.pipeline.eval_report import markdown_table, pct, write_text_atomic

GROUP_TITLES = {"loss": "Loss (L_lang)", "horizon": "Temporal horizon (keyframes)", "L'": "Reduced dimension L'",
                "rendering": "Rendering supervision (geometry)"}


def ablation_rows(table: list[tuple[str, str, str, str]]) -> list[dict]:
    """(group, value, run tag, eval.json) per row -> the row dicts of ``ablations.json``."""
    out = []
    for group, value, tag, path in table:
        r = val_row(tag, f"{group} {value}", read_eval(path), path)
        out.append({"group": group, "value": value, "run": tag, **{k: r[k] for k in
                    ("eval", "train_test", "tau", "geometric_iou", "miou", "map", "map_visible")}})
    return out


def baselines(path) -> dict:
    """The val baselines of one evaluation (the same scenes and points for every row): ground-height IoU and mIoU,
    the teacher projection's and chance's mAP (v)."""
    doc = read_eval(path)
    gh = doc.get("baseline_ground_height") or {}
    return {"ground_height_iou": gh.get("geometric_iou"), "ground_height_miou": gh.get("miou"),
            "teacher_projection_map_visible": (doc.get("baseline_teacher_projection") or {}).get("map_visible"),
            "chance_map_visible": (doc.get("baseline_chance") or {}).get("map_visible")}


def _paper(paper: dict, group: str, value: str) -> list[str]:
    got = paper.get(group, {}).get(value)
    if got is None:
        return ["-", "-", "-"]
    return ["-" if x is None else f"{x:.2f}" if i < 2 else f"{x:.1f}" for i, x in enumerate(got)]


def ablations_markdown(rows: list[dict], paper: dict, base: dict) -> str:
    """One table per group: ours on val beside the paper's figure, under the val baselines."""
    header = ["value", "run", "train / test", "tau", "IoU", "mIoU", "mAP", "mAP (v)", "paper IoU", "paper mIoU",
              "paper mAP (v)"]
    parts = ["## Ablations on the chosen recipe (val, seed 0, default teacher)\n",
             "IoU and mIoU at each row's own best val tau; the paper's figures are Occ3D-nuScenes / POP-3D "
             "(Full unless the row is an L'; its full L is 512).\n",
             f"Val baselines: ground height IoU {pct(base['ground_height_iou'], 2)}, mIoU "
             f"{pct(base['ground_height_miou'], 2)} (uses nothing); teacher projected onto LiDAR mAP (v) "
             f"{pct(base['teacher_projection_map_visible'])} (camera + LiDAR at test time); chance mAP (v) "
             f"{pct(base['chance_map_visible'])}.\n"]
    for group in dict.fromkeys(r["group"] for r in rows):
        body = [[r["value"], f"`{r['run']}`", r["train_test"], f"{r['tau']:g}", pct(r["geometric_iou"], 2),
                 pct(r["miou"], 2), pct(r["map"]), pct(r["map_visible"]), *_paper(paper, group, r["value"])]
                for r in rows if r["group"] == group]
        parts.append(f"### {GROUP_TITLES.get(group, group)}\n\n" + markdown_table(header, body) + "\n")
    return "\n".join(parts)


def save_ablations_png(rows: list[dict], path: Path, base: Optional[dict] = None) -> Path:
    """One panel per group: IoU, mIoU and mAP (v) of each value (bars, %), the ground-height IoU dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = list(dict.fromkeys(r["group"] for r in rows))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.6), squeeze=False)
    metrics = (("geometric_iou", "IoU"), ("miou", "mIoU"), ("map_visible", "mAP (v)"))
    for ax, group in zip(axes[0], groups):
        sub = [r for r in rows if r["group"] == group]
        x = np.arange(len(sub))
        for i, (key, label) in enumerate(metrics):
            vals = [np.nan if r[key] is None else 100 * r[key] for r in sub]
            ax.bar(x + (i - 1) * 0.27, vals, 0.27, label=label)
        if base and base.get("ground_height_iou") is not None:
            ax.axhline(100 * base["ground_height_iou"], color="0.3", ls="--", lw=1, label="ground height IoU")
        ax.set_xticks(x, [r["value"].replace("-no-lidar", "\nno LiDAR") for r in sub], fontsize=8)
        ax.set_title(GROUP_TITLES.get(group, group), fontsize=10)
        ax.set_ylabel("% (val)")
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def write_ablations(md: Path, js: Path, png: Optional[Path], table: list[tuple[str, str, str, str]],
                    paper: dict) -> list[dict]:
    """``ablations.md`` (the tables), ``ablations.json`` (the rows) and ``ablations.png``."""
    rows = ablation_rows(table)
    base = baselines(table[0][3])
    write_text_atomic(Path(js), json.dumps({"rows": rows, "baselines": base, "paper": paper}, indent=1) + "\n")
    if png is not None:
        save_ablations_png(rows, png, base)
    write_text_atomic(Path(md), ablations_markdown(rows, paper, base))
    return rows
