"""Results tables from ``langocc evaluate`` outputs (``eval.json``): one subcommand per table.

    python benchmarks/results_tables.py evals NAME=PATH [NAME=PATH ...] [--md OUT.md] [--png OUT.png]
    python benchmarks/results_tables.py by-size NAME=PATH[#ROW] ... [--edges 200,1000] [--md OUT.md] [--png OUT.png]
    python benchmarks/results_tables.py seeds --baseline NAME=PATH[#ROW] NAME=PATH[#ROW][+PATH[#ROW]] ...
        [--resample queries|scenes] [--resamples 10000] [--md OUT.md] [--json OUT.json] [--png OUT.png]

PATH is an ``eval.json`` or the folder that holds one. ROW names the set of per-query APs in it: ``retrieval`` (the
default) or ``baseline_teacher_projection`` (the teacher projected onto the LiDAR points, when the evaluation scored
it); any JSON object whose rows hold a ``per_query`` list is read the same way. Each table is printed as Markdown.

``evals``    geometric IoU and mIoU at the evaluation's tau, the best IoU of its tau sweep, mAP and mAP (v) of the
             retrieval benchmark and the teacher projection's mAP (v), one row per run; ``--png``: mAP (v) and mIoU
             as bars, the teacher projection as a marker.
``by-size``  mAP (v) of each run with its queries binned by size (visible positive points) at ``--edges`` (default
             200, 1000: small objects below 200 points, large ones from 1000 on; :func:`langocc.metrics.map_by_size`);
             ``--png``: grouped bars.
``seeds``    several seeds of one recipe against one baseline, paired over the queries (matched by token) that have
             an AP (v) in every one of them. ``NAME=A+B`` joins the queries of two files (e.g. one run's val and
             test evaluations). With ``ap_s(q)`` seed s's AP of query q::

                 d_q = (1/S) sum_s ap_s(q) - ap_base(q)        (the seeds' mean AP minus the baseline's, per query)
                 Delta = mean_q d_q = mean_s mAP_s - mAP_base

             and a 95 % interval of Delta from ``scipy.stats.bootstrap`` (BCa, ``--resamples`` resamples, paired:
             a resample keeps a query's ``d_q`` whole); the same per seed, the share of queries with ``d_q > 0`` and
             the seeds' spread (sample standard deviation of their mAPs). The interval says how sure the query set
             makes the mean over *these* seeds; the spread says how far another seed would move it. Queries of one
             scene are not independent (consecutive keyframes often ask for the same object): ``--resample scenes``
             draws whole scenes instead (a cluster bootstrap): with ``S_c = sum_{q in c} d_q`` and ``n_c`` the
             queries of scene c, a resample of the C scenes gives ``Delta* = sum S*_c / sum n*_c`` (BCa over the
             pairs ``(S_c, n_c)``); with one query per scene it is the query bootstrap. ``--png``: each seed's
             mAP (v) with its interval against the baseline, and the per-query scatter.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.stats import bootstrap

from langocc.metrics import map_by_size, mean_average_precision
from langocc.pipeline.eval_report import pct
from langocc.pipeline.viz import save_figure  # atomic PNG writing; selects the Agg backend

AP_FIELDS = ("ap", "ap_visible", "n_positive_in_grid", "n_positive_visible")


def write_text(path: Path, text: str) -> None:
    """``text`` to ``path`` through a temporary name beside it and ``os.replace`` (never a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_json(path: Path) -> dict:
    """The JSON object at ``path`` (an ``eval.json`` when ``path`` is a folder); anything else exits with one line."""
    path = path / "eval.json" if path.is_dir() else path
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {path}: not a readable JSON file ({e.__class__.__name__})")
    if not isinstance(doc, dict):
        raise SystemExit(f"error: {path}: not a JSON object")
    return doc


def split_spec(spec: str, form: str) -> tuple[str, str]:
    """``NAME=REST`` -> (NAME, REST); without '=' it exits naming the expected ``form``."""
    if "=" not in spec:
        raise SystemExit(f"error: {spec!r}: expected {form}")
    name, rest = spec.split("=", 1)
    return name, rest


# ------------------------------------------------------------------------------------------------------- evals
def read_run(spec: str) -> tuple[str, dict]:
    """``NAME=PATH`` -> (name, the figures of ``evals``)."""
    name, path = split_spec(spec, "NAME=PATH")
    path = Path(path)
    ev = read_json(path)
    if "occupancy" not in ev:
        raise SystemExit(f"error: {path}: not an eval.json of langocc evaluate")
    occ, ret = ev["occupancy"], ev.get("retrieval") or {}
    base = ev.get("baseline_teacher_projection") or {}
    sweep = ev.get("tau_sweep") or []
    best = max(sweep, key=lambda s: s.get("geometric_iou") or 0.0) if sweep else {}
    return name, {"tau": ev.get("tau"), "iou": occ.get("geometric_iou"), "miou": occ.get("miou"),
                  "best_iou": best.get("geometric_iou"), "tau_best": best.get("tau"), "map": ret.get("map"),
                  "map_v": ret.get("map_visible"), "proj_v": base.get("map_visible")}


def evals_markdown(runs: list[tuple[str, dict]]) -> str:
    lines = ["| run | IoU (tau) | best IoU of the sweep (tau) | mIoU | mAP | mAP (v) | teacher projection, mAP (v) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in runs:
        lines.append(f"| {name} | {pct(r['iou'], 2)} ({r['tau']}) | {pct(r['best_iou'], 2)} ({r['tau_best']}) | "
                     f"{pct(r['miou'], 2)} | {pct(r['map'])} | {pct(r['map_v'])} | {pct(r['proj_v'])} |")
    return "\n".join(lines) + "\n"


def evals_draw(runs: list[tuple[str, dict]], out: Path) -> None:
    import matplotlib.pyplot as plt  # Agg: langocc.pipeline.viz selected it on import

    names = [n for n, _ in runs]
    x = range(len(runs))
    fig, axes = plt.subplots(1, 2, figsize=(4 + 1.6 * len(runs), 3.6))
    for ax, key, title in ((axes[0], "map_v", "retrieval mAP (v), %"), (axes[1], "miou", "mIoU, %")):
        vals = [100.0 * (r[key] or 0.0) for _, r in runs]  # a figure the evaluation lacks: no bar, labelled '-'
        ax.bar(x, vals, color="tab:blue")
        for i, v, (_, r) in zip(x, vals, runs):
            ax.text(i, v, "-" if r[key] is None else f"{v:.1f}", ha="center", va="bottom", fontsize=8)
        proj = [(i, 100.0 * r["proj_v"]) for i, (_, r) in zip(x, runs) if r["proj_v"] is not None]
        if key == "map_v" and proj:
            ax.scatter([p[0] for p in proj], [p[1] for p in proj], marker="_", s=600, color="tab:red",
                       label="teacher projection", zorder=3)
            ax.set_ylim(0, 1.3 * max(vals + [p[1] for p in proj]))  # room for the legend above the markers
            ax.legend(fontsize=8, loc="upper left")
        ax.set_xticks(list(x), names, rotation=20, ha="right", fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, out)


def evals_main(args) -> str:
    runs = [read_run(s) for s in args.runs]
    if args.png:
        evals_draw(runs, args.png)
    return evals_markdown(runs)


# ----------------------------------------------------------------------------------------------------- by-size
def read_spec(spec: str) -> tuple[str, list]:
    """``NAME=PATH[#ROW]`` -> (name, per-query records); anything unreadable exits with one line naming it."""
    name, rest = split_spec(spec, "NAME=PATH[#ROW]")
    path_s, _, row = rest.partition("#")
    path = Path(path_s)
    doc = read_json(path)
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


def by_size_markdown(runs: list[tuple[str, list]], bins: list[list]) -> str:
    """The table of each run's mAP (v) and its ``bins`` (:func:`map_by_size` of the run, in the same order)."""
    head = [f"{label} (n = {n})" for label, _, n in bins[0]]
    lines = ["| run | mAP (v) | " + " | ".join(head) + " |", "|---" * (2 + len(head)) + "|"]
    for (name, recs), b in zip(runs, bins):
        whole = mean_average_precision([q.ap_visible for q in recs if q.ap_visible is not None])
        cells = [pct(m) + ("" if n == b0[2] else f" (n = {n})") for (_, m, n), b0 in zip(b, bins[0])]
        lines.append(f"| {name} | {pct(whole)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def by_size_draw(runs: list[tuple[str, list]], bins: list[list], out: Path) -> None:
    """Grouped bars of ``bins`` (one group per size bin, one bar per run) written to ``out``."""
    import matplotlib.pyplot as plt  # Agg: langocc.pipeline.viz selected it on import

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


def by_size_main(args) -> str:
    try:
        edges = [int(e) for e in args.edges.split(",") if e.strip()]
        map_by_size([], edges)
    except ValueError as e:
        raise SystemExit(f"error: --edges {args.edges!r}: {e}")
    runs = [read_spec(s) for s in args.runs]
    bins = [map_by_size(recs, edges) for _, recs in runs]  # once, for the table and the picture
    if args.png:
        by_size_draw(runs, bins, args.png)
    return by_size_markdown(runs, bins)


# ------------------------------------------------------------------------------------------------------- seeds
def read_joined(spec: str) -> tuple[str, list]:
    """``NAME=PART[+PART...]``, each PART a ``PATH[#ROW]`` of :func:`read_spec`: their per-query records joined
    (e.g. the val and the test queries of one run); a token twice exits with one line naming it."""
    name, rest = split_spec(spec, "NAME=PATH[#ROW][+PATH[#ROW]...]")
    records, seen = [], set()
    for part in rest.split("+"):
        for q in read_spec(f"{name}={part}")[1]:
            if q.token is not None and q.token in seen:
                raise SystemExit(f"error: {part}: query token {q.token} is already in {name!r}")
            seen.add(q.token)
            records.append(q)
    return name, records


def aligned_aps(base: list, runs: list[list], names: list[str]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(tokens, baseline APs [Q], runs' APs [S, Q]) on the queries with a finite AP (v) in the baseline and every
    run, matched by token; a run that lacks one of the baseline's tokens exits with one line naming it (``names``:
    the baseline's and the runs' specs, ``NAME=PATH...``, as the errors name them)."""
    def by_token(recs, name):
        if any(getattr(q, "token", None) is None for q in recs):
            raise SystemExit(f"error: {name}: its per-query records carry no token to match the queries by")
        return {q.token: q.ap_visible for q in recs}
    b = by_token(base, names[0])
    maps = [by_token(r, n) for r, n in zip(runs, names[1:])]
    for m, n in zip(maps, names[1:]):
        missing = sorted(set(b) - set(m))
        if missing:
            raise SystemExit(f"error: {n}: no AP for query token {missing[0]} of the baseline "
                             f"({len(missing)} missing): not the same benchmark")

    def finite(x):
        return x is not None and math.isfinite(x)
    tokens = [t for t in b if finite(b[t]) and all(finite(m[t]) for m in maps)]
    if len(tokens) < 2:
        raise SystemExit(f"error: {names[0]}: fewer than two queries with an AP (v) in every run")
    return tokens, np.array([b[t] for t in tokens]), np.array([[m[t] for t in tokens] for m in maps])


def scenes_of(records: list, tokens: list[str], name: str) -> np.ndarray:
    """(Q,) scene of each token's record; a record without one exits with one line naming ``name``."""
    scene = {q.token: getattr(q, "scene", None) for q in records}
    missing = [t for t in tokens if not scene.get(t)]
    if missing:
        raise SystemExit(f"error: {name}: query token {missing[0]} has no scene ({len(missing)} without): "
                         "--resample scenes needs the records' scenes (langocc evaluate writes them)")
    return np.array([scene[t] for t in tokens], dtype=object)


def paired_interval(diff: np.ndarray, n_resamples: int, seed: int,
                    clusters: np.ndarray | None = None) -> tuple[float, float]:
    """95 % BCa bootstrap interval of ``mean(diff)`` (``scipy.stats.bootstrap``): over the queries, or, given
    ``clusters`` (one label per query), over whole clusters as the module docstring states."""
    if np.allclose(diff, diff[0]):  # no spread: BCa is undefined, the interval is the value
        return float(diff[0]), float(diff[0])
    rng = np.random.default_rng(seed)
    if clusters is None:
        res = bootstrap((diff,), np.mean, n_resamples=n_resamples, confidence_level=0.95, method="BCa",
                        random_state=rng)
    else:
        labels, inverse = np.unique(clusters.astype(str), return_inverse=True)
        if labels.size < 2:
            raise SystemExit("error: --resample scenes: all queries are of one scene")
        sums = np.bincount(inverse, weights=diff, minlength=labels.size)
        counts = np.bincount(inverse, minlength=labels.size).astype(np.float64)

        def ratio(s, n, axis=-1):
            return s.sum(axis=axis) / n.sum(axis=axis)
        res = bootstrap((sums, counts), ratio, paired=True, vectorized=True, n_resamples=n_resamples,
                        confidence_level=0.95, method="BCa", random_state=rng)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def compare(base: np.ndarray, runs: np.ndarray, n_resamples: int = 10_000, seed: int = 0,
            clusters: np.ndarray | None = None) -> dict:
    """The figures of ``seeds`` (module docstring) for baseline APs [Q] and runs' APs [S, Q] (fractions, not %);
    ``clusters``: each query's scene, to resample scenes instead of queries."""
    rows = []
    for ap in runs:
        lo, hi = paired_interval(ap - base, n_resamples, seed, clusters)
        rows.append({"map_v": float(ap.mean()), "delta": float((ap - base).mean()), "low": lo, "high": hi,
                     "queries_above": int((ap > base).sum())})
    d = runs.mean(0) - base
    lo, hi = paired_interval(d, n_resamples, seed, clusters)
    maps = [r["map_v"] for r in rows]
    n_scenes = int(np.unique(clusters.astype(str)).size) if clusters is not None else None
    return {"n_queries": int(base.size), "n_scenes": n_scenes, "baseline_map_v": float(base.mean()), "runs": rows,
            "mean": {"map_v": float(np.mean(maps)), "sd": statistics.stdev(maps) if len(maps) > 1 else 0.0,
                     "delta": float(d.mean()), "low": lo, "high": hi, "queries_above": int((d > 0).sum())}}


def seeds_markdown(names: list[str], res: dict) -> str:
    """One row per run, the seeds' mean, the baseline; differences in points with their intervals."""
    b = res["baseline_map_v"]
    q = res["n_queries"]

    def row(name, r, extra=""):
        ratio = r["map_v"] / b if b > 0 else float("nan")
        return (f"| {name} | {pct(r['map_v'])}{extra} | {ratio:.2f}x | {100 * r['delta']:+.1f} "
                f"[{100 * r['low']:+.1f}, {100 * r['high']:+.1f}] | {r['queries_above']} of {q} |")
    over = f"the {q} queries" if res.get("n_scenes") is None else f"the {res['n_scenes']} scenes of the {q} queries"
    lines = [f"| run | mAP (v) | / baseline | difference, points [95 % interval over {over}] | "
             f"queries above the baseline |", "|---|---|---|---|---|"]
    lines += [row(n, r) for n, r in zip(names[1:], res["runs"])]
    m = res["mean"]
    lines.append(row(f"**mean of {len(res['runs'])}**", m, f" (sd {100 * m['sd']:.1f})"))
    lines.append(f"| {names[0]} (baseline) | {pct(b)} | 1.00x | - | - |")
    return "\n".join(lines) + "\n"


def seeds_draw(names: list[str], base: np.ndarray, runs: np.ndarray, res: dict, out: Path) -> None:
    """Left: each run's mAP (v) with its interval, the mean, the baseline as a line; right: per query, the
    baseline's AP against the runs' mean AP (above the diagonal: the runs retrieve it better)."""
    import matplotlib.pyplot as plt  # Agg: langocc.pipeline.viz selected it on import

    fig, (ax, sc) = plt.subplots(1, 2, figsize=(9.5, 3.8), gridspec_kw={"width_ratios": [1.3, 1]})
    rows = [*res["runs"], res["mean"]]
    labels = [*names[1:], f"mean of {len(res['runs'])}"]
    b = res["baseline_map_v"]
    x = np.arange(len(rows))
    vals = np.array([100 * r["map_v"] for r in rows])
    err = np.array([[100 * (r["delta"] - r["low"]), 100 * (r["high"] - r["delta"])] for r in rows]).T
    ax.bar(x, vals, 0.6, color=["C0"] * len(res["runs"]) + ["C2"], yerr=err, capsize=4)
    ax.axhline(100 * b, color="C3", ls="--", label=f"{names[0]}: {100 * b:.1f}")
    for xi, v in zip(x, vals):
        ax.text(xi, v + 0.3, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, labels, fontsize=7, rotation=20)
    unit = "the queries" if res.get("n_scenes") is None else "the scenes"
    ax.set_ylabel(f"mAP (v), % (bars: 95 % interval of the\ndifference to the baseline, over {unit})", fontsize=7)
    ax.legend(fontsize=7, loc="lower right")
    m = runs.mean(0)
    sc.scatter(100 * base, 100 * m, s=14)
    sc.plot([0, 100], [0, 100], color="grey", lw=0.8)
    sc.set_xlabel(f"{names[0]}: AP (v) per query, %", fontsize=7)
    sc.set_ylabel(f"mean of the {len(res['runs'])} runs: AP (v), %", fontsize=7)
    sc.set_title(f"{res['mean']['queries_above']} of {res['n_queries']} queries above the diagonal", fontsize=8)
    sc.set_xlim(0, 100)
    sc.set_ylim(0, 100)
    fig.tight_layout()
    save_figure(fig, out)


def seeds_main(args) -> str:
    if args.resamples < 100:
        raise SystemExit(f"error: --resamples {args.resamples}: at least 100")
    specs = [read_joined(args.baseline), *(read_joined(s) for s in args.runs)]
    names = [n for n, _ in specs]
    tokens, base, runs = aligned_aps(specs[0][1], [r for _, r in specs[1:]], [args.baseline, *args.runs])
    clusters = scenes_of(specs[0][1], tokens, args.baseline) if args.resample == "scenes" else None
    res = compare(base, runs, args.resamples, args.seed, clusters)
    if args.json:
        write_text(args.json, json.dumps({"names": names, "tokens": tokens, **res}, indent=1))
    if args.png:
        seeds_draw(names, base, runs, res, args.png)
    return seeds_markdown(names, res)


# -------------------------------------------------------------------------------------------------------- main
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="table", required=True)
    evals = sub.add_parser("evals", help="several evaluations side by side")
    evals.add_argument("runs", nargs="+", help="NAME=PATH (an eval.json or its folder)")
    evals.set_defaults(run=evals_main)
    size = sub.add_parser("by-size", help="mAP (v) split by the queries' size")
    size.add_argument("runs", nargs="+", help="NAME=PATH[#ROW] (an eval.json or its folder)")
    size.add_argument("--edges", default="200,1000", help="bin edges on the visible positive count (comma-separated)")
    size.set_defaults(run=by_size_main)
    seeds = sub.add_parser("seeds", help="seeds of a recipe against a baseline, paired over the queries")
    seeds.add_argument("--baseline", required=True,
                       help="NAME=PATH[#ROW][+PATH[#ROW]] of the baseline (e.g. eval.json#baseline_teacher_projection)")
    seeds.add_argument("runs", nargs="+", help="NAME=PATH[#ROW][+PATH[#ROW]] of each run")
    seeds.add_argument("--resamples", type=int, default=10_000)
    seeds.add_argument("--seed", type=int, default=0, help="of the bootstrap's resampling")
    seeds.add_argument("--resample", choices=("queries", "scenes"), default="queries",
                       help="what the bootstrap draws: queries, or whole scenes (their queries are not independent)")
    seeds.add_argument("--json", type=Path, default=None, help="also write the figures here")
    seeds.set_defaults(run=seeds_main)
    for p in (evals, size, seeds):
        p.add_argument("--md", type=Path, default=None, help="also write the table here")
        p.add_argument("--png", type=Path, default=None, help="also draw the figure here")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    table = args.run(args)
    print(table, end="")
    if args.md:
        write_text(args.md, table)
    if args.png:
        print(f"picture: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
