"""Write a whole synthetic dataroot: scenes rendered in parallel processes, tables assembled in scene order.

Atomicity: everything is written into ``.<out>.tmp-<pid>`` beside ``out`` and renamed onto ``out`` as the last
step, after ``synthetic/manifest.json`` (settings + sha256 of every file). A rerun with the same settings over a
complete dataroot is a no-op; other settings, or a non-empty folder that is not a synthetic dataroot, are refused.
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import queue
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from langocc.errors import DataError

from .config import SynthConfig
from .files import sha256_file, write_json
from .nuscenes_tables import write_tables
from .retrieval_benchmark import assign_splits, write_benchmark
from .scene_render import SceneJob, SceneResult, render_scene, scene_names

log = logging.getLogger(__name__)

MANIFEST = "synthetic/manifest.json"


@dataclass
class SynthSummary:
    out: Path
    version: str
    already_complete: bool
    n_scenes: int
    n_samples: int
    n_images: int
    preview: Path
    train_scenes: list[str]
    val_scenes: list[str]
    test_scenes: list[str] = field(default_factory=list)


def _run_job(job: SceneJob, progress_queue) -> SceneResult:
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)  # one BLAS thread per worker process: the processes already fill the cores
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        pass
    return render_scene(job, progress=(lambda: progress_queue.put(1)) if progress_queue is not None else None)


def _summary(cfg: SynthConfig, out: Path, already: bool, splits: dict) -> SynthSummary:
    return SynthSummary(out, cfg.version, already, cfg.scenes, cfg.scenes * cfg.frames, cfg.scenes * cfg.frames * 6,
                        out / "synthetic/preview.png", splits["train"], splits["val"], splits.get("test", []))


def check_existing(cfg: SynthConfig, out: Path) -> SynthSummary | None:
    """Summary if ``out`` already holds this exact world; DataError if it holds something else."""
    if not out.exists():
        return None
    if not out.is_dir():
        raise DataError(f"{out} exists and is not a folder")
    manifest = out / MANIFEST
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        if m.get("config") == cfg.identity():
            return _summary(cfg, out, True, m["splits"])
        raise DataError(f"{out} already holds a synthetic world with other settings ({m.get('config')}); "
                        f"choose another --out")
    if any(out.iterdir()):
        raise DataError(f"{out} is not empty and is not a synthetic dataroot; choose another --out")
    return None


def generate_dataroot(cfg: SynthConfig, out: Path, progress: bool = False) -> SynthSummary:
    """Write the dataroot of ``cfg`` to ``out`` (see docs/synthetic-world.md); returns what was written."""
    cfg.validate()
    out = Path(out)
    existing = check_existing(cfg, out)
    if existing is not None:
        log.info("%s already holds this world; nothing to do", out)
        return existing
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        split_of = cfg.scene_splits()
        jobs = [SceneJob(cfg, i, split_of[i], str(tmp), write_preview=(i == 0)) for i in range(cfg.scenes)]
        results = _run_jobs(cfg, jobs, progress)
        results.sort(key=lambda r: r.scene_index)
        _write_dataset_files(cfg, tmp, results, split_of)
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    names = [scene_names(cfg, i)["scene_name"] for i in range(cfg.scenes)]
    return _summary(cfg, out, False, _splits(names, split_of))


def _splits(names: list[str], split_of: list[str]) -> dict[str, list[str]]:
    """split -> scene names: train and val always, test when the world has test scenes."""
    return {s: [n for n, of in zip(names, split_of) if of == s] for s in ("train", "val", "test")
            if s != "test" or s in split_of}


def _run_jobs(cfg: SynthConfig, jobs: list[SceneJob], progress: bool) -> list[SceneResult]:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.scenes * cfg.frames, unit="frame", desc="synth", dynamic_ncols=True, disable=None)
    try:
        n_workers = min(cfg.workers, len(jobs), os.cpu_count() or 1)
        if n_workers <= 1:
            return [render_scene(job, progress=(lambda: bar.update(1)) if bar else None) for job in jobs]
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Manager() as manager:
            q = manager.Queue()
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
                futures = [pool.submit(_run_job, job, q) for job in jobs]
                pending = set(futures)
                while pending:
                    try:
                        q.get(timeout=0.2)
                        if bar:
                            bar.update(1)
                    except queue.Empty:
                        pass
                    finished = {f for f in pending if f.done()}
                    for f in finished:
                        f.result()  # re-raise a worker's error
                    pending -= finished
                while not q.empty():
                    q.get()
                    if bar:
                        bar.update(1)
                return [f.result() for f in futures]
    finally:
        if bar:
            bar.close()


def _write_dataset_files(cfg: SynthConfig, root: Path, results: list[SceneResult], split_of: list[str]) -> None:
    write_tables(root, cfg.version, [r.tables for r in results])
    instances = [rec for r in results for rec in r.instances]
    write_json(root / "synthetic/instances.json",
               {"schema": "synthetic_instances.v2", "dataroot_version": cfg.version, "instances": instances}, indent=1)
    names = [r.tables["scene"][0]["name"] for r in results]
    splits = _splits(names, split_of)
    write_json(root / "splits.json", splits)
    write_json(root / "annotations.json", {
        "train_split": splits["train"], "val_split": splits["val"],
        **({"test_split": splits["test"]} if "test" in splits else {}),
        "scene_infos": {n: r.occ3d_info for n, r in zip(names, results)}}, indent=1)
    write_benchmark(root, assign_splits([row for r in results for row in r.retrieval]))
    counts = [sum(r.class_voxel_counts[c] for r in results) for c in range(18)]
    files = sorted(p for p in root.rglob("*") if p.is_file())
    write_json(root / MANIFEST, {
        "generator": "langocc synth", "config": cfg.identity(), "version": cfg.version, "splits": splits,
        "occ3d_voxel_counts": counts,
        "files": {p.relative_to(root).as_posix(): sha256_file(p) for p in files}}, indent=1)
