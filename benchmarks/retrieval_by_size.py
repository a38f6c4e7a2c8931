"""Where the retrieval AP is: mAP (v) of several results split by the queries' size (their visible positive points).

Each ``NAME=PATH[#ROW]`` names one set of per-query APs: PATH is an ``eval.json`` of ``langocc evaluate`` (or the
folder that holds one; ROW ``retrieval``, the default, or ``baseline_teacher_projection``) or the ``--json`` of
``benchmarks/retrieval_ceiling.py`` (ROW is one of its row names, e.g. ``teacher projection`` or ``checkpoint: its
2D head projected onto LiDAR``). The queries are binned by ``n_positive_visible`` at ``--edges`` (default 200, 1000:
small objects below 200 visible points, large ones from 1000 on) and each bin's mAP (v) is printed
(:func:`langocc.metrics.map_by_size`), as a Markdown table and, with ``--png``, as grouped bars.

Usage: python benchmarks/retrieval_by_size.py NAME=PATH[#ROW] [NAME=...] [--edges 200,1000] [--png OUT.png] [--md OUT.md]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace

from langocc.metrics import map_by_size, mean_average_precision
from langocc.pipeline.viz import save_figure  # atomic PNG writing; selects the Agg backend

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_experiments import atomic_write, pct  # noqa: E402

AP_FIELDS = ("ap", "ap_visible", "n_positive_in_grid", "n_positive_visible")


def read_spec(spec: str) -> tuple[str, list]:
    """``NAME=PATH[#ROW]`` -> (name, per-query records); anything unreadable exits with one line naming it."""
    if "=" not in spec:
        raise SystemExit(f"error: {spec!r}: expected NAME=PATH[#ROW]")
    name, rest = spec.split("=", 1)
    path_s, _, row = rest.partition("#")
    path = Path(path_s)
    path = path / "eval.json" if path.is_dir() else path
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {path}: not a readable JSON file ({e.__class__.__name__})")
    if not isinstance(doc, dict):
        raise SystemExit(f"error: {path}: not an eval.json or a retrieval_ceiling.py --json")
    row = row or ("retrieval" if "occupancy" in doc else "")
    entry = doc.get(row) if row else None
    if not isinstance(entry, dict) or not isinstance(entry.get("per_query"), list):
        rows = sorted(k for k, v in doc.items() if isinstance(v, dict) and "per_query" in v)
        what = f"no per-query row {row!r}" if row else "name one of its rows as PATH#ROW"
        raise SystemExit(f"error: {path}: {what}; it has {rows}")
    records = []
    for q in entry["per_query"]:
        if not all(k in q for k in AP_FIELDS):
            raise SystemExit(f"error: {path}#{row}: a per-query record lacks one of {list(AP_FIELDS)}")
        records.append(SimpleNamespace(**{k: q[k] for k in AP_FIELDS}, token=q.get("token"), query=q.get("query"),
                                       scene=q.get("scene")))
    return name, records


def markdown(runs: list[tuple[str, list]], bins: list[list]) -> str:
    """The table of each run's mAP (v) and its ``bins`` (:func:`map_by_size` of the run, in the same order)."""
    head = [f"{label} (n = {n})" for label, _, n in bins[0]]
    lines = ["| run | mAP (v) | " + " | ".join(head) + " |", "|---" * (2 + len(head)) + "|"]
    for (name, recs), b in zip(runs, bins):
        whole = mean_average_precision([q.ap_visible for q in recs if q.ap_visible is not None])
        cells = [pct(m, 1) + ("" if n == b0[2] else f" (n = {n})") for (_, m, n), b0 in zip(b, bins[0])]
        lines.append(f"| {name} | {pct(whole, 1)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def draw(runs: list[tuple[str, list]], bins: list[list], out: Path) -> None:
    """Grouped bars of ``bins`` (one group per size bin, one bar per run) written to ``out``."""
    import matplotlib.pyplot as plt  # Agg: langocc.pipeline.viz selected it on import
    import numpy as np

    labels = [f"{label}\n(n = {n})" for label, _, n in bins[0]]
    width = 0.8 / len(runs)
    fig, ax = plt.subplots(figsize=(3 + 1.1 * len(labels) * max(1.0, 0.45 * len(runs)), 3.6))
    for i, ((name, _), b) in enumerate(zip(runs, bins)):
        x = np.arange(len(b)) + (i - (len(runs) - 1) / 2) * width
        vals = [100.0 * m if m == m else 0.0 for _, m, _ in b]  # a bin without a query of this run: no bar, '-'
        ax.bar(x, vals, width, label=name)
        for xi, v, (_, m, _) in zip(x, vals, b):
            ax.text(xi, v, f"{v:.1f}" if m == m else "-", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlabel("queries by visible positive LiDAR points", fontsize=8)
    ax.set_ylabel("mAP (v), %", fontsize=8)
    ax.set_ylim(0, 115)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    save_figure(fig, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="NAME=PATH[#ROW] (an eval.json, its folder, or a retrieval_ceiling json)")
    ap.add_argument("--edges", default="200,1000", help="bin edges on the visible positive count (comma-separated)")
    ap.add_argument("--png", type=Path, default=None, help="also draw the grouped bars here")
    ap.add_argument("--md", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    try:
        edges = [int(e) for e in args.edges.split(",") if e.strip()]
        map_by_size([], edges)
    except ValueError as e:
        raise SystemExit(f"error: --edges {args.edges!r}: {e}")
    runs = [read_spec(s) for s in args.runs]
    bins = [map_by_size(recs, edges) for _, recs in runs]  # once, for the table and the picture
    table = markdown(runs, bins)
    print(table, end="")
    if args.md:
        atomic_write(args.md, table)
    if args.png:
        draw(runs, bins, args.png)
        print(f"picture: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
