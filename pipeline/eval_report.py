"""Writing evaluation results: JSON and Markdown tables laid out like the paper's (per-class table:detailed,
table:occ3d, table:openvoc). Numbers in the tables are percentages; '-' where a value does not exist."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from typing import Optional, Sequence

from langocc.metrics.occupancy import OCC3D_CLASS_NAMES, OccupancyScores

SHORT_NAMES = {
    "construction_vehicle": "cons. vehicle",
    "traffic_cone": "traffic cone",
    "driveable_surface": "driv. surf.",
    "other_flat": "other flat",
}


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` under a temporary name in its folder, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_json(data: dict, path: Path) -> Path:
    """JSON with nan / inf written as null."""
    return write_text_atomic(path, json.dumps(_clean(data), indent=2) + "\n")


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def pct(x: Optional[float], digits: int = 1) -> str:
    """``100 x`` with ``digits`` decimals, '-' for None / nan."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{100 * x:.{digits}f}"


def occupancy_header() -> list[str]:
    return ["Method", "Train / test", "IoU", "mIoU"] + [SHORT_NAMES.get(c, c) for c in OCC3D_CLASS_NAMES[:17]]


def occupancy_row(method: str, scores: OccupancyScores, mode: str) -> list[str]:
    """One row of the per-class table: IoU, mIoU (2 decimals) then each class IoU (1 decimal), in %."""
    return [method, mode, pct(scores.geometric_iou, 2), pct(scores.miou, 2)] + [
        pct(scores.per_class_iou.get(c)) for c in OCC3D_CLASS_NAMES[:17]
    ]


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def modes(result) -> str:
    """``train / test`` modality codes of the evaluated model, from its run's config (C = cameras, L = LiDAR)."""
    m = result.modalities
    return "-" if m is None else f"{m.code('train')} / {m.code('test')}"


def interval(iv, digits: int = 1) -> str:
    """``[lo, hi]`` in %, '' when there is no interval."""
    if not iv or iv[0] is None:
        return ""
    return f" [{pct(iv[0], digits)}, {pct(iv[1], digits)}]"


def signed_interval(iv, digits: int = 1) -> str:
    """``[+lo, +hi]`` of a difference in points, '-' when there is none."""
    if not iv or iv[0] is None:
        return "-"
    return f"[{100 * iv[0]:+.{digits}f}, {100 * iv[1]:+.{digits}f}]"


def retrieval_rows(result) -> list[list[str]]:
    iv = (result.intervals or {}).get("retrieval", {})
    rows = []
    if result.retrieval is not None:
        rows.append([result.method, modes(result), pct(result.retrieval.map),
                     pct(result.retrieval.map_visible) + interval(iv.get("map_visible"))])
    if result.baseline is not None:
        rows.append(["Teacher projected onto LiDAR (MaskCLIP row)", "- / C+L", "-",
                     pct(result.baseline.map_visible) + interval(iv.get("baseline_map_visible"))])
    if result.chance:
        rows.append(["Chance (random ranking)", "- / -", pct(result.chance.get("map")),
                     pct(result.chance.get("map_visible"))])
    return rows


TEACHER_OCCUPANCY_ROW = "Teacher projected onto the LiDAR sweep, voxelised"


def occupancy_rows(result) -> list[list[str]]:
    iv = (result.intervals or {}).get("occupancy", {})
    row = occupancy_row(result.method, result.occupancy, modes(result))
    row[2] += interval(iv.get("geometric_iou"), 2)
    row[3] += interval(iv.get("miou"), 2)
    rows = [row]
    if result.ground_height is not None:
        g = occupancy_row("Ground height (one layer at z = 0)", result.ground_height, "- / -")
        g[2] += interval(iv.get("ground_height_geometric_iou"), 2)
        rows.append(g)
    if result.teacher_occupancy is not None:
        t = occupancy_row(TEACHER_OCCUPANCY_ROW, result.teacher_occupancy, "- / C+L")
        t[2] += interval(iv.get("teacher_projection_geometric_iou"), 2)
        t[3] += interval(iv.get("teacher_projection_miou"), 2)
        rows.append(t)
    if result.gt_geometry is not None:
        m = result.modalities
        mode = "-" if m is None else f"{m.code('train')} / {m.code('test')} + GT occupancy"
        d = occupancy_row(f"{result.method} at the ground-truth geometry (diagnostic)", result.gt_geometry, mode)
        d[2] = "-"  # 100 by construction
        d[3] += interval(iv.get("gt_geometry_miou"), 2)
        rows.append(d)
    return rows


def _interval_note(result) -> str:
    parts = []
    for what, key in (("occupancy", "occupancy"), ("retrieval", "retrieval")):
        iv = (result.intervals or {}).get(key)
        if iv:
            unit = {"query": "queries"}.get(iv["unit"], iv["unit"] + "s")
            parts.append(f"{what}: over {iv['n_units']} {unit}")
    if not parts:
        return ""
    return (" Brackets: 95 % percentile-bootstrap intervals (" + "; ".join(parts) + "). Train / test: what the "
            "model used (C cameras, L LiDAR), read from its run's config and its init_from chain.")


def _difference(point_a, point_b, iv, digits: int = 1) -> str:
    """``ours - baseline`` in points with its paired interval."""
    if point_a is None or point_b is None or not np.isfinite(point_a) or not np.isfinite(point_b):
        return signed_interval(iv, digits)
    return f"{100 * (point_a - point_b):+.{digits}f} {signed_interval(iv, digits)}"


def _difference_lines(result) -> list[str]:
    iv = result.intervals or {}
    occ, ret = iv.get("occupancy", {}), iv.get("retrieval", {})
    lines = []
    if occ.get("geometric_iou_minus_ground_height") and result.occupancy and result.ground_height:
        o, g = result.occupancy, result.ground_height
        lines.append("- ours - ground height: geometric IoU "
                     f"{_difference(o.geometric_iou, g.geometric_iou, occ['geometric_iou_minus_ground_height'])} points, "
                     f"mIoU {_difference(o.miou, g.miou, occ.get('miou_minus_ground_height'), 2)} points")
    t = result.teacher_occupancy
    if occ.get("miou_minus_teacher_projection") and result.occupancy and t is not None:
        lines.append("- ours - teacher projected onto the LiDAR sweep: mIoU "
                     f"{_difference(result.occupancy.miou, t.miou, occ['miou_minus_teacher_projection'], 2)} points")
    r = result.retrieval
    if ret.get("map_visible_minus_baseline") and r and result.baseline:
        lines.append("- ours - teacher projection: mAP (v) "
                     f"{_difference(r.map_visible, result.baseline.map_visible, ret['map_visible_minus_baseline'])} points")
    if ret.get("map_visible_minus_chance") and r and result.chance:
        lines.append("- ours - chance: mAP (v) "
                     f"{_difference(r.map_visible, result.chance.get('map_visible'), ret['map_visible_minus_chance'])} points")
    return lines


def _missing_note(result) -> str:
    r = result.retrieval
    if r is None or not r.n_without_positive:
        return ""
    return (f" {r.n_without_positive} of {r.n_queries} queries have no positive point inside the model's grid: AP 0, "
            f"counted in the means (the authors' rule).")


def render_markdown(result) -> str:
    """The Markdown report of an :class:`~langocc.pipeline.evaluate.EvaluationResult`."""
    m = result.meta
    parts = [
        f"# Evaluation of {result.method}",
        "",
        f"checkpoint `{m.get('checkpoint')}` (step {m.get('checkpoint_step')}), cache `{m.get('cache')}` "
        f"(teacher {m.get('teacher_id')}, L={m.get('cache_feature_dim')}, model L={m.get('model_feature_dim')}), "
        f"split `{m.get('split')}`: {m.get('n_keyframes')} keyframes, {m.get('n_keyframes_with_occ3d')} with Occ3D "
        f"labels, {m.get('n_retrieval_queries')} retrieval queries; {m.get('seconds')} s.",
        "",
    ]
    if result.modalities is not None:
        parts += [f"Uses at training time: {', '.join(result.modalities.train)}; at test time: "
                  f"{', '.join(result.modalities.test)}.{_interval_note(result)}", ""]
    if result.occupancy is not None:
        parts += [
            f"## Zero-shot semantic occupancy (Occ3D, mask_camera, tau = {result.tau:g}), % IoU",
            "",
            markdown_table(occupancy_header(), occupancy_rows(result)),
            "",
        ]
        notes = []
        if result.teacher_occupancy is not None:
            notes.append("The teacher row labels each voxel that holds a point of the keyframe's LiDAR sweep seen by "
                         "a camera with the prompt closest to its points' teacher features, and leaves every other "
                         "voxel free: its IoU is the sweep's coverage, its per-class IoU what the teacher and the "
                         "vocabulary can tell apart.")
        if result.gt_geometry is not None:
            notes.append("The diagnostic row takes the occupied voxels from the ground truth and the labels from "
                         "the model (no method: it reads the labels' geometry), so its mIoU is what the model's "
                         "semantics alone give.")
        if notes:
            parts += [" ".join(notes), ""]
        recall = {c: v for c, v in (result.occupancy.occupied_recall or {}).items() if v is not None and v == v}
        if recall and not (result.meta or {}).get("geometry_only"):
            parts += [f"Occupied recall of {result.method} at tau = {result.tau:g} (the share of each class's voxels it "
                      "predicts occupied, whatever the label; a class lost to the geometry has a low one): "
                      + ", ".join(f"{SHORT_NAMES.get(c, c)} {pct(v, 0)}" for c, v in recall.items()) + ".", ""]
        if result.sweep:
            best = max(result.sweep, key=lambda s: -1 if s["geometric_iou"] is None else s["geometric_iou"])
            parts += [
                "Density threshold sweep (geometric IoU / mIoU, %): "
                + ", ".join(f"tau={s['tau']:g}: {pct(s['geometric_iou'], 2)} / {pct(s['miou'], 2)}" for s in result.sweep)
                + f". Best geometric IoU at tau={best['tau']:g}.",
                "",
            ]
    rows = retrieval_rows(result)
    if rows:
        parts += [
            "## Open-vocabulary retrieval (POP-3D format), % AP",
            "",
            "mAP over LiDAR points inside the grid; mAP (v) over the in-grid points visible in a camera."
            + _missing_note(result),
            "",
            markdown_table(["Method", "Train / test", "mAP", "mAP (v)"], rows),
            "",
        ]
    diffs = _difference_lines(result)
    if diffs:
        parts += ["Paired differences (95 % intervals, the same resamples for both):", ""]
        parts += diffs + [""]
    if result.files:
        parts += ["## Files", ""] + [f"- {k}: `{v}`" for k, v in sorted(result.files.items())] + [""]
    return "\n".join(parts)


def write_markdown(result, path: Path) -> Path:
    return write_text_atomic(path, render_markdown(result))
