"""The benchmark's selection and its results tables (docs/benchmark.md), from ``langocc evaluate``'s ``eval.json``.

**Selection** (:func:`select_variant`), on the val evaluations only: each variant's tau is the threshold of its
sweep with the highest val geometric IoU (the lowest such tau on a tie); the chosen variant has the highest val
mIoU at its tau, ties (equal to 0.01 points) broken by the higher val geometric IoU at its tau, then by the order
of the variants.

**Test figures** of a row with S seeds over the U test scenes: the mean over the seeds of each seed's figure, e.g.
``IoU = (1/S) sum_s IoU(sum_{u} M_{s,u})`` with ``M_{s,u}`` seed s's confusion matrix summed over the scored
keyframes of scene u, and ``mAP (v) = (1/S) sum_s mean_{q} AP_s(q)``. Its 95 % interval is the percentile
bootstrap over whole test scenes (:mod:`langocc.metrics.intervals`): a resample draws U scenes with replacement
and recomputes the seed mean on them; a difference between two rows, or a ratio, is computed on the same
resamples (paired). The interval covers the scene-to-scene spread, not the spread of another seed (the per-seed
table shows that).
"""
from __future__ import annotations

import json
import math
import subprocess
import warnings
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from langocc.errors import DataError
from langocc.metrics import intervals
from langocc.metrics.occupancy import OCC3D_CLASS_NAMES, geometric_iou, mean_iou, per_class_iou
from langocc.metrics.retrieval import QueryAP
from langocc.pipeline.eval_baselines import chance_aps
from langocc.pipeline.eval_report import (interval, markdown_table, occupancy_header, pct, signed_interval,
                                         write_text_atomic)

SELECTION_RULE = ("highest val mIoU at the variant's tau (its sweep's best val geometric IoU), ties (equal to "
                  "0.01 points) broken by the higher val geometric IoU, then by the variant order")
CAR = OCC3D_CLASS_NAMES.index("car")


def read_eval(path) -> dict:
    """The ``eval.json`` at ``path``; a DataError naming it when it is missing or not an evaluation."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a readable eval.json ({exc.__class__.__name__})") from None
    if not isinstance(doc, dict) or "tau_sweep" not in doc:
        raise DataError(f"{path}: not an eval.json of langocc evaluate")
    return doc


def _modes(doc: dict) -> str:
    m = doc.get("modalities") or {}
    if not m:
        return "-"
    code = {w: "C+L" if any(s.startswith("LiDAR") for s in m.get(w, [])) else "C" for w in ("train", "test")}
    return f"{code['train']} / {code['test']}"


# -------------------------------------------------------------------------------------------------- selection
def best_tau(doc: dict) -> dict:
    """The sweep point of the highest geometric IoU (the lowest tau among equal ones): tau, geometric_iou, miou."""
    sweep = [s for s in doc.get("tau_sweep") or [] if s.get("geometric_iou") is not None]
    if not sweep:
        raise DataError(f"evaluation {doc.get('meta', {}).get('checkpoint')} has no tau sweep (no Occ3D labels?)")
    best = max(sorted(sweep, key=lambda s: s["tau"]), key=lambda s: s["geometric_iou"])
    return {"tau": float(best["tau"]), "geometric_iou": best["geometric_iou"], "miou": best.get("miou")}


def val_row(variant: str, title: str, doc: dict, eval_path: str = "") -> dict:
    """One row of the val table: the variant at its tau, and its retrieval figures."""
    ret = doc.get("retrieval") or {}
    return {"variant": variant, "title": title, "eval": eval_path, "train_test": _modes(doc), **best_tau(doc),
            "map": ret.get("map"), "map_visible": ret.get("map_visible")}


def select_variant(rows: list[dict]) -> dict:
    """The chosen row of the val table (module docstring: the pre-registered rule)."""
    if not rows:
        raise DataError("no val evaluation to select from")

    def key(i_row):
        i, r = i_row
        miou = -math.inf if r.get("miou") is None else round(100 * r["miou"], 2)
        iou = -math.inf if r.get("geometric_iou") is None else r["geometric_iou"]
        return (miou, iou, -i)

    return max(enumerate(rows), key=key)[1]


def write_selection(path: Path, table: list[tuple[str, str, str]], refuse_change: bool = False) -> dict:
    """Select from the val evaluations ``table`` ((variant, title, eval.json path) each) and write the selection
    to ``path``. ``refuse_change``: a test evaluation exists, so a selection other than the one in ``path`` is a
    DataError (the test scenes are read by the recipe chosen before them)."""
    rows = [val_row(n, t, read_eval(e), e) for n, t, e in table]
    chosen = select_variant(rows)
    sel = {"rule": SELECTION_RULE, "variants": rows, "chosen": chosen["variant"], "tau": chosen["tau"]}
    path = Path(path)
    if refuse_change and path.is_file():
        old = json.loads(path.read_text())
        if (old.get("chosen"), old.get("tau")) != (sel["chosen"], sel["tau"]):
            raise DataError(f"{path} chose {old.get('chosen')} at tau {old.get('tau')} and the test scenes were "
                            f"evaluated with it; the val figures choose {sel['chosen']} at tau {sel['tau']}: "
                            "a selection after reading test is refused (start a new --out)")
    write_text_atomic(path, json.dumps(sel, indent=1) + "\n")
    return sel


def selection_markdown(sel: dict) -> str:
    """The val table with the chosen variant in bold."""
    header = ["variant", "recipe", "train / test", "tau (best val IoU)", "IoU", "mIoU", "mAP", "mAP (v)"]
    rows = []
    for r in sel["variants"]:
        name = f"**{r['variant']}** (chosen)" if r["variant"] == sel["chosen"] else r["variant"]
        rows.append([name, r["title"], r["train_test"], f"{r['tau']:g}", pct(r["geometric_iou"], 2),
                     pct(r["miou"], 2), pct(r["map"]), pct(r["map_visible"])])
    return ("## Validation: the recipe variants (first seed, default teacher, Reduced)\n\n"
            + markdown_table(header, rows) + f"\n\nSelection rule: {sel['rule']}. Chosen: **{sel['chosen']}**, "
            f"tau {sel['tau']:g}.\n")


# ------------------------------------------------------------------------------------------------ test figures
class Row:
    """The test figures of one row (one or several seeds' evaluations on the same test scenes), as statistics of
    resampled scene indices (module docstring)."""

    def __init__(self, docs: list[dict], scenes: list[str]):
        self.docs = docs
        unit = {s: i for i, s in enumerate(scenes)}
        self.n = len(scenes)
        self.conf = np.stack([self._scene_conf(d, unit, "confusion") for d in docs])
        self.ground = self._scene_conf(docs[0], unit, "ground_height_confusion")
        self.ap = [self._aps(d.get("retrieval"), unit, "ap") for d in docs]
        self.ap_v = [self._aps(d.get("retrieval"), unit, "ap_visible") for d in docs]
        self.proj_v = self._aps(docs[0].get("baseline_teacher_projection"), unit, "ap_visible")
        qs = [QueryAP(**q) for q in ((docs[0].get("retrieval") or {}).get("per_query") or [])]
        self.chance_v = (np.asarray(chance_aps(qs, visible=True), dtype=np.float64),
                         np.asarray([unit.get(q.scene, 0) for q in qs], dtype=np.int64))

    def _scene_conf(self, doc: dict, unit: dict, field: str) -> np.ndarray:
        out = np.zeros((self.n, 18, 18), dtype=np.int64)
        for k in doc.get("occupancy_per_keyframe") or []:
            out[unit[k["scene"]]] += np.asarray(k[field], dtype=np.int64)
        return out

    @staticmethod
    def _aps(entry: Optional[dict], unit: dict, field: str) -> tuple[np.ndarray, np.ndarray]:
        per = (entry or {}).get("per_query") or []
        vals = np.asarray([np.nan if q.get(field) is None else q[field] for q in per], dtype=np.float64)
        return vals, np.asarray([unit[q["scene"]] for q in per], dtype=np.int64)

    # statistics: resampled scene indices -> figure
    def occ(self, metric: Callable) -> Callable[[np.ndarray], float]:
        return lambda idx: float(np.mean([metric(c[idx].sum(axis=0)) for c in self.conf]))

    def ground_occ(self, metric: Callable) -> Callable[[np.ndarray], float]:
        return lambda idx: float(metric(self.ground[idx].sum(axis=0)))

    def _pooled(self, per_seed: list) -> Callable[[np.ndarray], float]:
        stats = [intervals.pooled_mean_statistic(v, u) if v.size else None for v, u in per_seed]
        return lambda idx: float(np.mean([s(idx) for s in stats])) if all(stats) else float("nan")

    def map(self) -> Callable[[np.ndarray], float]:
        return self._pooled(self.ap)

    def map_v(self) -> Callable[[np.ndarray], float]:
        return self._pooled(self.ap_v)

    def proj(self) -> Callable[[np.ndarray], float]:
        return self._pooled([self.proj_v])

    def chance(self) -> Callable[[np.ndarray], float]:
        return self._pooled([self.chance_v])

    def class_iou(self) -> np.ndarray:
        """(17,) the seeds' mean per-class IoU (nan where no seed has the class)."""
        per = np.stack([per_class_iou(c.sum(axis=0))[:17] for c in self.conf])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a class no seed has: nan, as the tables show '-'
            return np.nanmean(per, axis=0)


def _all(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.int64)


def _fig(stat: Callable, n: int, digits: int = 1) -> str:
    """The figure on every scene with its interval, in %."""
    return pct(_nan_none(stat(_all(n))), digits) + interval(intervals.bootstrap(stat, n), digits)


def paired_difference_text(a: Callable, b: Callable, n: int, digits: int = 1) -> str:
    """``a - b`` in points with its paired 95 % interval over resampled scene indices (statistics of :class:`Row`)."""
    point = a(_all(n)) - b(_all(n))
    if not np.isfinite(point):
        return "-"
    return f"{100 * point:+.{digits}f} {signed_interval(intervals.paired_difference(a, b, n), digits)}"


def _ratio(a: Callable, b: Callable, n: int) -> tuple[float, str]:
    def r(idx):
        d = b(idx)
        return a(idx) / d if d else float("nan")
    point = r(_all(n))
    if not np.isfinite(point):
        return float("nan"), "-"
    lo, hi = intervals.bootstrap(r, n)
    return point, f"{point:.2f}x" + (f" [{lo:.2f}, {hi:.2f}]" if lo is not None else "")


def _nan_none(x: float) -> Optional[float]:
    return None if x is None or not np.isfinite(x) else float(x)


def _git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=here, text=True,
                             capture_output=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def results_markdown(selection: dict, evals: list[tuple[str, dict, dict]], command: str = "",
                     options: Optional[dict] = None) -> str:
    """The benchmark's results page. ``evals``: (row, run key as a dict, eval.json document) of every test
    evaluation (:func:`langocc.pipeline.benchmark.report_rows`)."""
    scenes = sorted({k["scene"] for _, _, d in evals for k in d.get("occupancy_per_keyframe") or []}
                    | {q["scene"] for _, _, d in evals for q in (d.get("retrieval") or {}).get("per_query") or []})
    n = len(scenes)
    groups: dict[tuple, list] = {}
    for row, key, doc in evals:
        groups.setdefault((row, key["teacher"], key["model"]), []).append((key, doc))
    rows = {g: Row([d for _, d in v], scenes) for g, v in groups.items()}
    teachers = list(dict.fromkeys(g[1] for g in groups))

    def label(g):
        row, teacher, model = g
        seeds = len(groups[g])
        what = f"ours ({selection['chosen']})" if row == "ours" else f"{row} ({groups[g][0][0]['variant']})"
        return f"{what}, {model.capitalize()}, {teacher} teacher, {seeds} seed{'s' if seeds > 1 else ''}"

    o = options or {}
    parts = ["# Benchmark results", "",
             f"Command: `{command}`; code: `{_git_commit()}`. World seed {o.get('world_seed')}: "
             f"{o.get('train_scenes')} train / {o.get('val_scenes')} val / {o.get('test_scenes')} test scenes x "
             f"{o.get('frames')} keyframes; budget {o.get('pretrain_steps')} + {o.get('finetune_steps')} steps; "
             f"seeds {o.get('seeds')}. Test scenes ({n}): {', '.join(scenes)}; scored once, at tau "
             f"{selection['tau']:g} (chosen on val) for the chosen recipe.", "",
             selection_markdown(selection),
             "## Test: zero-shot semantic occupancy (Occ3D, mask_camera), % IoU", "",
             "Brackets: 95 % percentile-bootstrap intervals over the test scenes (the mean over the seeds "
             "recomputed on each resample). Train / test: C cameras, L LiDAR.", ""]
    occ_rows = []
    for g, r in rows.items():
        cls = r.class_iou()
        occ_rows.append([label(g), _modes(r.docs[0]), _fig(r.occ(geometric_iou), n, 2), _fig(r.occ(mean_iou), n, 2)]
                        + [pct(_nan_none(c)) for c in cls])
    first = next(iter(rows.values()))
    gcls = per_class_iou(first.ground.sum(axis=0))[:17]
    occ_rows.append(["Ground height (one layer at z = 0)", "- / -", _fig(first.ground_occ(geometric_iou), n, 2),
                     _fig(first.ground_occ(mean_iou), n, 2)] + [pct(_nan_none(c)) for c in gcls])
    parts += [markdown_table(occupancy_header(), occ_rows), ""]

    parts += ["## Test: open-vocabulary retrieval (POP-3D format), % AP", ""]
    ret_rows = []
    for g, r in rows.items():
        ratio = _ratio(r.map_v(), r.proj(), n)[1]
        ret_rows.append([label(g), _modes(r.docs[0]), pct(_nan_none(r.map()(_all(n)))), _fig(r.map_v(), n), ratio])
    for t in teachers:
        r = next(r for g, r in rows.items() if g[1] == t)
        ret_rows.append([f"Teacher projected onto LiDAR ({t} teacher)", "- / C+L", "-", _fig(r.proj(), n), "1.00x"])
        ret_rows.append([f"Chance ({t} teacher's queries)", "- / -", "-", pct(_nan_none(r.chance()(_all(n)))), "-"])
    parts += [markdown_table(["Method", "Train / test", "mAP", "mAP (v)", "mAP (v) / teacher projection"], ret_rows),
              ""]

    parts += ["## Test: paired differences (points, 95 % intervals over the test scenes)", ""]
    for g, r in rows.items():
        if g[0] != "ours":
            continue
        line = (f"- {label(g)}: IoU - ground height {paired_difference_text(r.occ(geometric_iou), r.ground_occ(geometric_iou), n)}, "
                f"mIoU - ground height {paired_difference_text(r.occ(mean_iou), r.ground_occ(mean_iou), n, 2)}, "
                f"mAP (v) - teacher projection {paired_difference_text(r.map_v(), r.proj(), n)}")
        for other in ("random weights", "no LiDAR in training"):
            b = rows.get((other, g[1], g[2]))
            if b is not None:
                line += (f"; - {other}: IoU {paired_difference_text(r.occ(geometric_iou), b.occ(geometric_iou), n)}, mIoU "
                         f"{paired_difference_text(r.occ(mean_iou), b.occ(mean_iou), n, 2)}, mAP (v) {paired_difference_text(r.map_v(), b.map_v(), n)}")
        parts.append(line)
    parts.append("")

    parts += ["## Test: every run", ""]
    seed_rows = []
    for row, key, doc in evals:
        occ, ret = doc.get("occupancy") or {}, doc.get("retrieval") or {}
        seed_rows.append([row, f"{key['variant']} {key['model']} {key['teacher']}", str(key["seed"]),
                          f"{doc.get('tau'):g}", pct(occ.get("geometric_iou"), 2), pct(occ.get("miou"), 2),
                          pct((occ.get("per_class_iou") or {}).get("car")), pct(ret.get("map")),
                          pct(ret.get("map_visible"))])
    parts += [markdown_table(["row", "run", "seed", "tau", "IoU", "mIoU", "car", "mAP", "mAP (v)"], seed_rows), ""]

    parts += ["## Targets (docs/benchmark.md; targets, not conditions)", ""]
    for g, r in rows.items():
        if g[0] != "ours":
            continue
        a = _all(n)
        car = float(np.mean([per_class_iou(c.sum(axis=0))[CAR] for c in r.conf]))
        ratio, ratio_s = _ratio(r.map_v(), r.proj(), n)
        need = 1.3 if g[1] == "maskclip-like" else 1.0
        checks = [("mIoU >= 15", r.occ(mean_iou)(a) >= 0.15, pct(_nan_none(r.occ(mean_iou)(a)), 2)),
                  ("car IoU >= 30", np.isfinite(car) and car >= 0.30, pct(_nan_none(car))),
                  ("IoU above ground height", r.occ(geometric_iou)(a) > r.ground_occ(geometric_iou)(a),
                   paired_difference_text(r.occ(geometric_iou), r.ground_occ(geometric_iou), n)),
                  (f"mAP (v) >= {need:.1f}x the teacher projection", np.isfinite(ratio) and ratio >= need, ratio_s)]
        parts.append(f"- {label(g)}: " + "; ".join(f"{what}: {'met' if ok else 'not met'} ({v})"
                                                   for what, ok, v in checks))
    parts.append("")
    return "\n".join(parts)


def write_results(path: Path, selection: dict, evals: list[tuple[str, dict, str]], command: str = "",
                  options: Optional[dict] = None) -> Path:
    """``results_markdown`` of the eval.json files ``evals`` ((row, run key, path) each), written to ``path``."""
    docs = [(row, key, read_eval(p)) for row, key, p in evals]
    return write_text_atomic(path, results_markdown(selection, docs, command, options))
