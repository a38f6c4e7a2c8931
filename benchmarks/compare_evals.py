"""Side-by-side table and bar chart of several ``langocc evaluate`` results (``eval.json``).

For each ``NAME=PATH`` (PATH: an ``eval.json`` or the folder that holds one) it reads the geometric IoU and mIoU at
the evaluation's tau, the best IoU of its tau sweep, mAP and mAP (v) of the retrieval benchmark, and the
teacher-projection baseline's mAP (v) when the evaluation ran it. It prints a Markdown table and, with ``--png``,
draws mAP (v) and mIoU per run as bars, with each run's teacher projection as a marker.

Usage: python benchmarks/compare_evals.py NAME=RUN/eval [NAME=...] [--png OUT.png] [--md OUT.md]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from langocc.pipeline.viz import save_figure  # atomic PNG writing; selects the Agg backend

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_experiments import atomic_write, best_tau, load_eval, pct  # noqa: E402


def read_run(spec: str) -> tuple[str, dict]:
    """``NAME=PATH`` -> (name, figures); a missing or unreadable eval.json exits with one line naming it."""
    if "=" not in spec:
        raise SystemExit(f"error: {spec!r}: expected NAME=PATH")
    name, path = spec.split("=", 1)
    path = Path(path)
    path = path / "eval.json" if path.is_dir() else path
    ev = load_eval(path)
    if ev is None or "occupancy" not in ev:
        raise SystemExit(f"error: {path}: not a readable eval.json of langocc evaluate")
    occ, ret = ev["occupancy"], ev.get("retrieval") or {}
    base = ev.get("baseline_teacher_projection") or {}
    best, tau_best = best_tau(ev)
    return name, {"tau": ev.get("tau"), "iou": occ.get("geometric_iou"), "miou": occ.get("miou"),
                  "best_iou": best, "tau_best": tau_best, "map": ret.get("map"),
                  "map_v": ret.get("map_visible"), "proj_v": base.get("map_visible")}


def markdown(runs: list[tuple[str, dict]]) -> str:
    lines = ["| run | IoU (tau) | best IoU of the sweep (tau) | mIoU | mAP | mAP (v) | teacher projection, mAP (v) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in runs:
        lines.append(f"| {name} | {pct(r['iou'])} ({r['tau']}) | {pct(r['best_iou'])} ({r['tau_best']}) | "
                     f"{pct(r['miou'])} | {pct(r['map'], 1)} | {pct(r['map_v'], 1)} | {pct(r['proj_v'], 1)} |")
    return "\n".join(lines) + "\n"


def draw(runs: list[tuple[str, dict]], out: Path) -> None:
    import matplotlib.pyplot as plt  # Agg: langocc.pipeline.viz selected it on import

    names = [n for n, _ in runs]
    x = range(len(runs))
    fig, axes = plt.subplots(1, 2, figsize=(4 + 1.6 * len(runs), 3.6))
    for ax, key, title in ((axes[0], "map_v", "retrieval mAP (v), %"), (axes[1], "miou", "mIoU, %")):
        vals = [100.0 * (r[key] or 0.0) for _, r in runs]  # a figure the evaluation lacks: no bar, labelled '-'
        ax.bar(x, vals, color="tab:blue")
        for i, v, (_, r) in zip(x, vals, runs):
            ax.text(i, v, "-" if r[key] is None else f"{v:.1f}", ha="center", va="bottom", fontsize=8)
        if key == "map_v":
            proj = [(i, 100.0 * r["proj_v"]) for i, (_, r) in zip(x, runs) if r["proj_v"] is not None]
            if proj:
                ax.scatter([p[0] for p in proj], [p[1] for p in proj], marker="_", s=600, color="tab:red",
                           label="teacher projection", zorder=3)
                ax.set_ylim(0, 1.3 * max(vals + [p[1] for p in proj]))  # room for the legend above the markers
                ax.legend(fontsize=8, loc="upper left")
        ax.set_xticks(list(x), names, rotation=20, ha="right", fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="NAME=PATH (an eval.json or its folder)")
    ap.add_argument("--png", type=Path, default=None, help="also draw the bars here")
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    runs = [read_run(s) for s in args.runs]
    table = markdown(runs)
    print(table, end="")
    if args.md:
        atomic_write(args.md, table)
    if args.png:
        draw(runs, args.png)
        print(f"picture: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
