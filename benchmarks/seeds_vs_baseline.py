"""Several seeds of one recipe against one baseline on retrieval mAP (v): per seed, their mean, and a paired
bootstrap over the queries of the difference.

The unit the benchmark samples is the query (30 on the 26-scene world's val), so a difference of one or two points
between two mAPs can be the luck of which queries there are. For ``--baseline NAME=PATH[#ROW]`` and the runs
``NAME=PATH[#ROW]`` (each an ``eval.json`` of ``langocc evaluate`` or its folder, or a row of
``benchmarks/retrieval_ceiling.py --json``, as in ``retrieval_by_size.py``; ``NAME=A+B`` joins the queries of two
such files, e.g. one run's evaluations on the val and on the test queries), on the queries that have an AP (v) in
every one of them (matched by token):

    d_q = (1/S) sum_s ap_s(q) - ap_base(q)                (the seeds' mean AP minus the baseline's, per query)
    Delta = mean_q d_q = mean_s mAP_s - mAP_base

and a 95 % interval of Delta from ``scipy.stats.bootstrap`` (BCa, 10 000 resamples of the queries, paired:
each resample keeps a query's ``d_q`` whole), the same per seed, the share of queries with ``d_q > 0``, and the
seeds' spread (sample standard deviation of their mAPs). The interval says how sure the query set makes us of the
mean over *these* seeds; the spread says how much another seed would move it.

Queries of one scene are not independent (consecutive keyframes often ask for the same object), so
``--resample scenes`` draws whole scenes instead (a cluster bootstrap; the records need their ``scene``, which
``langocc evaluate`` and ``retrieval_ceiling.py`` write). With ``S_c = sum_{q in c} d_q`` and ``n_c`` the queries of
scene ``c``, each resample of the C scenes gives ``Delta* = sum S*_c / sum n*_c`` (BCa over the pairs
``(S_c, n_c)``); with one query per scene it is the query bootstrap.

    python benchmarks/seeds_vs_baseline.py --baseline "projection=ID.ceiling.json#teacher projection" \\
        "seed 0=RUN0/eval_points" "seed 1=RUN1/eval_points" ... [--png OUT.png] [--md OUT.md] [--json OUT.json]

Prints a Markdown table; ``--png`` draws the seeds' mAP (v) against the baseline and the per-query scatter.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

import numpy as np
from scipy.stats import bootstrap

from langocc.pipeline.viz import save_figure  # atomic PNG writing; selects the Agg backend

sys.path.insert(0, str(Path(__file__).resolve().parent))
from retrieval_by_size import read_spec  # noqa: E402
from run_experiments import atomic_write, pct  # noqa: E402


def split_parts(rest: str) -> list[str]:
    """``PATH[#ROW][+PATH[#ROW]...]`` -> its parts. A ``+`` starts a new part unless the part before it names a row
    and the text after it up to the next ``#`` is no existing path: row names of ``retrieval_ceiling.py`` hold
    ``+`` ("teacher of keyframes t-12..t+12")."""
    pieces = rest.split("+")
    parts = [pieces[0]]
    for piece in pieces[1:]:
        if "#" in parts[-1] and not Path(piece.split("#", 1)[0]).exists():
            parts[-1] += "+" + piece
        else:
            parts.append(piece)
    return parts


def read_joined(spec: str) -> tuple[str, list]:
    """``NAME=PART[+PART...]``, each PART a ``PATH[#ROW]`` of :func:`retrieval_by_size.read_spec` (split by
    :func:`split_parts`): their per-query records joined (e.g. the val and the test queries of one run); a token
    twice exits with one line naming it."""
    if "=" not in spec:
        raise SystemExit(f"error: {spec!r}: expected NAME=PATH[#ROW][+PATH[#ROW]...]")
    name, rest = spec.split("=", 1)
    records, seen = [], set()
    for part in split_parts(rest):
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
                         "--resample scenes needs the records' scenes (rerun langocc evaluate or retrieval_ceiling.py, "
                         "which write them)")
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
    """The figures of the module docstring for baseline APs [Q] and runs' APs [S, Q] (fractions, not %);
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


def markdown(names: list[str], res: dict) -> str:
    """The table: one row per run, the seeds' mean, the baseline; differences in points with their intervals."""
    b = res["baseline_map_v"]
    q = res["n_queries"]

    def row(name, r, extra=""):
        ratio = r["map_v"] / b if b > 0 else float("nan")
        return (f"| {name} | {pct(r['map_v'], 1)}{extra} | {ratio:.2f}x | {100 * r['delta']:+.1f} "
                f"[{100 * r['low']:+.1f}, {100 * r['high']:+.1f}] | {r['queries_above']} of {q} |")
    over = f"the {q} queries" if res.get("n_scenes") is None else f"the {res['n_scenes']} scenes of the {q} queries"
    lines = [f"| run | mAP (v) | / baseline | difference, points [95 % interval over {over}] | "
             f"queries above the baseline |", "|---|---|---|---|---|"]
    lines += [row(n, r) for n, r in zip(names[1:], res["runs"])]
    m = res["mean"]
    lines.append(row(f"**mean of {len(res['runs'])}**", m, f" (sd {100 * m['sd']:.1f})"))
    lines.append(f"| {names[0]} (baseline) | {pct(b, 1)} | 1.00x | - | - |")
    return "\n".join(lines) + "\n"


def draw(names: list[str], base: np.ndarray, runs: np.ndarray, res: dict, out: Path) -> None:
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True,
                    help="NAME=PATH[#ROW][+PATH[#ROW]] of the baseline (e.g. an eval.json#baseline_teacher_projection)")
    ap.add_argument("runs", nargs="+",
                    help="NAME=PATH[#ROW][+PATH[#ROW]] of each run (an eval.json, its folder, a ceiling row)")
    ap.add_argument("--resamples", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0, help="of the bootstrap's resampling")
    ap.add_argument("--resample", choices=("queries", "scenes"), default="queries",
                    help="what the bootstrap draws: queries, or whole scenes (their queries are not independent)")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.resamples < 100:
        raise SystemExit(f"error: --resamples {args.resamples}: at least 100")
    specs = [read_joined(args.baseline), *(read_joined(s) for s in args.runs)]
    names = [n for n, _ in specs]
    tokens, base, runs = aligned_aps(specs[0][1], [r for _, r in specs[1:]], [args.baseline, *args.runs])
    clusters = scenes_of(specs[0][1], tokens, args.baseline) if args.resample == "scenes" else None
    res = compare(base, runs, args.resamples, args.seed, clusters)
    table = markdown(names, res)
    print(table, end="")
    if args.md:
        atomic_write(args.md, table)
    if args.json:
        atomic_write(args.json, json.dumps({"names": names, "tokens": tokens, **res}, indent=1))
    if args.png:
        draw(names, base, runs, res, args.png)
        print(f"picture: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
