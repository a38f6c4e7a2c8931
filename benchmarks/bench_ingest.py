"""Ingest throughput versus ``cp`` of the same input on the same disk, side by side in one run.

    .venv/bin/python benchmarks/bench_ingest.py [--workdir DIR] [--dataroot DIR --version V [--occ3d DIR]]
        [--repeats 3] [--compression lz4] [--cache cold|warm|both]

Without ``--dataroot`` it writes a synthetic nuScenes-format world (``langocc synth``) into ``--workdir`` (default:
a temp folder): ``--scenes`` scenes x ``--keyframes`` keyframes x 6 cameras at ``--image-scale`` (1.0 = 1600 x 900
JPEGs, as nuScenes), a 34,720-point LIDAR_TOP sweep with lidarseg and instance ids per keyframe, and Occ3D labels.

The set of input files is what one untimed ingest run opens (recorded with a ``sys.addaudithook`` "open" hook:
the tables it loads, the keyframe JPEGs / PNGs / point files / label files, Occ3D labels.npz, splits.json,
instances.json), so both contenders read exactly the same files and bytes. Each repeat: ``cp --parents`` of those
files (one ``cp`` per input root) into a fresh folder on the same disk followed by ``sync``, and
``Ingest(...).run()`` (table loading, validation, MCAP writing with fsync, manifest) into a fresh folder on the
same disk followed by ``sync``; the order alternates between repeats (cp first in even repeats, ingest first in
odd ones) so a drifting machine load biases neither. Before each contender the input files are either evicted
from the page cache (``cold``: ``sync`` then posix_fadvise DONTNEED on each file, no root needed and nothing else
dropped: what a dataset larger than RAM sees) or read once (``warm``). Both throughputs use the same byte count
(ratio = t_cp / t_ingest); the median ratio per mode is printed with the load average. Target: ratio >= 0.5.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time


def _files_ingest_reads(cfg, roots: list[str]) -> dict[str, list[str]]:
    """Files under ``roots`` that ``Ingest(cfg).run()`` opens: {root: sorted paths relative to it}.

    Runs in a forked child with a ``sys.addaudithook`` "open" hook (hooks cannot be removed, so the timed
    process never carries one).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
        return pool.submit(_probe_reads, cfg, roots).result()


def _probe_reads(cfg, roots: list[str]) -> dict[str, list[str]]:
    from langocc.pipeline.ingest import Ingest

    roots = [os.path.abspath(r) for r in roots]
    seen: set[str] = set()

    def hook(event, args) -> None:
        if event == "open" and isinstance(args[0], str):
            seen.add(os.path.abspath(args[0]))

    sys.addaudithook(hook)
    Ingest(dataclasses.replace(cfg, workers=1)).run()  # same files with any --workers; opened in this process
    out: dict[str, list[str]] = {}
    for path in sorted(seen):
        root = max((r for r in roots if path.startswith(r + os.sep) or path == r), key=len, default=None)
        if root is not None and os.path.isfile(path):
            rel = os.path.relpath(path, root) if path != root else os.path.basename(path)
            out.setdefault(root if path != root else os.path.dirname(root), []).append(rel)
    return out


def _input_paths(dataroot: str, version: str, occ3d: str | None) -> list[str]:
    """What ingest reads: the tables, samples/ (sweeps/ only with --sweeps), lidarseg/, synthetic/, splits.json."""
    names = [version, "samples", "lidarseg", "synthetic", "splits.json"]
    paths = [os.path.join(dataroot, n) for n in names if os.path.exists(os.path.join(dataroot, n))]
    if occ3d:
        paths.append(occ3d)
    return paths


def _du(paths: list[str]) -> int:
    total = 0
    for p in paths:
        if os.path.isfile(p):
            total += os.path.getsize(p)
            continue
        for dirpath, _, files in os.walk(p):
            total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    return total


def _sync() -> None:
    os.sync()


def _files(paths: list[str]) -> list[str]:
    out = []
    for p in paths:
        if os.path.isfile(p):
            out.append(p)
        for dirpath, _, names in os.walk(p):
            out.extend(os.path.join(dirpath, n) for n in names)
    return out


def _evict(paths: list[str]) -> None:
    """Drop these files' pages from the page cache (posix_fadvise DONTNEED, no root needed) after a sync."""
    os.sync()
    for path in _files(paths):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def _children_cpu() -> float:
    """User + system CPU seconds of finished child processes (cp; ingest --workers)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _prepare(mode: str, inputs: list[str]) -> None:
    if mode == "cold":
        _evict(inputs)
    else:
        _sync()
        for path in _files(inputs):
            with open(path, "rb") as f:
                while f.read(1 << 22):
                    pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default=None, help="folder on the disk under test (default: a temp folder)")
    ap.add_argument("--dataroot", default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--occ3d", default=None)
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--keyframes", type=int, default=10)
    ap.add_argument("--image-scale", type=float, default=1.0, help="of the generated world (1.0 = 1600 x 900)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compression", default="lz4", choices=["none", "lz4", "zstd"])
    ap.add_argument("--workers", type=int, default=1, help="ingest --workers (scene processes)")
    ap.add_argument("--read-threads", type=int, default=None, help="IngestConfig.read_threads (default: its default)")
    ap.add_argument("--without-occ3d", action="store_true", help="ingest without --occ3d (cameras + LiDAR only)")
    ap.add_argument("--hash-inputs", action="store_true", help="ingest with hash_inputs (sha256 of every input file in the manifest)")
    ap.add_argument("--cache", default="both", choices=["cold", "warm", "both"],
                    help="cold: evict the input files from the page cache before each contender (what a real, larger "
                         "than RAM dataset sees); warm: read once beforehand so both read from memory")
    args = ap.parse_args()

    from langocc.pipeline.ingest import Ingest, IngestConfig

    work = args.workdir or tempfile.mkdtemp(prefix="bench_ingest_")
    os.makedirs(work, exist_ok=True)
    if args.dataroot is None:
        from langocc.pipeline.synth import SynthConfig, generate_dataroot

        params = dict(scenes=args.scenes, frames=args.keyframes, image_scale=args.image_scale)
        root = os.path.join(work, "dataroot")
        marker = os.path.join(work, "dataroot.params.json")
        if os.path.isfile(marker) and json.load(open(marker)) == params:
            print(f"reusing the generated dataroot {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
            t = time.perf_counter()
            generate_dataroot(SynthConfig(**params), root, progress=False)
            json.dump(params, open(marker, "w"))
            print(f"generated dataroot in {time.perf_counter() - t:.1f} s: {root}")
        dataroot, version, occ3d = root, "v1.0-synth", os.path.join(root, "gts")
        if args.without_occ3d:
            occ3d = None
    else:
        dataroot, version, occ3d = args.dataroot, args.version, args.occ3d
    def make_cfg(out: str) -> IngestConfig:
        extra = {"hash_inputs": True} if args.hash_inputs else {}
        if args.read_threads is not None:
            extra["read_threads"] = args.read_threads
        return IngestConfig(dataroot=dataroot, version=version, out_dir=out, occ3d_dir=occ3d, compression=args.compression,
                            workers=args.workers, **extra)

    probe = os.path.join(work, "mcap_probe")
    shutil.rmtree(probe, ignore_errors=True)
    read_sets = _files_ingest_reads(make_cfg(probe), _input_paths(dataroot, version, occ3d))
    shutil.rmtree(probe)
    inputs = [os.path.join(root, rel) for root, rels in read_sets.items() for rel in rels]
    n_bytes = sum(os.path.getsize(p) for p in inputs)
    not_read = _du(_input_paths(dataroot, version, occ3d)) - n_bytes
    print(f"input: {n_bytes / 1e6:.1f} MB in {len(inputs)} files, exactly those ingest opens ({dataroot}, {version}, "
          f"occ3d={'yes' if occ3d else 'no'}; {not_read / 1e6:.1f} MB in those folders not read); ingest --workers "
          f"{args.workers} --compression {args.compression} read_threads {getattr(make_cfg(probe), 'read_threads', 'n/a')}{' hash_inputs' if args.hash_inputs else ''}; "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")

    def run_cp(r: int) -> tuple[float, float]:
        dst = os.path.join(work, f"cp_{r}")
        t = time.perf_counter()
        children0 = _children_cpu()
        for i, (root, rels) in enumerate(read_sets.items()):
            os.makedirs(os.path.join(dst, str(i)))
            subprocess.run(["cp", "--parents", *rels, os.path.join(dst, str(i))], cwd=root, check=True)
        cpu = _children_cpu() - children0
        _sync()
        elapsed = time.perf_counter() - t
        shutil.rmtree(dst)
        return elapsed, cpu

    def run_ingest(r: int) -> tuple[float, float, int]:
        out = os.path.join(work, f"mcap_{r}")
        t = time.perf_counter()
        cpu0, children0 = time.process_time(), _children_cpu()
        report = Ingest(make_cfg(out)).run()
        _sync()
        elapsed = time.perf_counter() - t
        cpu = time.process_time() - cpu0 + _children_cpu() - children0
        out_bytes = sum(res.entry["bytes"] for res in report.results)
        shutil.rmtree(out)
        return elapsed, cpu, out_bytes

    modes = ["cold", "warm"] if args.cache == "both" else [args.cache]
    for mode in modes:
        ratios, cpu_ms = [], []
        load0 = os.getloadavg()[0]
        for r in range(args.repeats):
            if r % 2 == 0:
                _prepare(mode, inputs)
                t_cp, cpu_cp = run_cp(r)
                _prepare(mode, inputs)
                t_ing, cpu_ing, out_bytes = run_ingest(r)
            else:
                _prepare(mode, inputs)
                t_ing, cpu_ing, out_bytes = run_ingest(r)
                _prepare(mode, inputs)
                t_cp, cpu_cp = run_cp(r)
            cp_tp, ing_tp = n_bytes / t_cp, n_bytes / t_ing  # same bytes for both: ratio = t_cp / t_ingest
            ratios.append(ing_tp / cp_tp)
            cpu_ms.append((cpu_cp * 1e3 / (n_bytes / 1e6), cpu_ing * 1e3 / (n_bytes / 1e6)))
            print(
                f"[{mode} cache] repeat {r} ({'cp first' if r % 2 == 0 else 'ingest first'}): cp {t_cp:.2f} s ({cp_tp / 1e6:.0f} MB/s, "
                f"CPU {cpu_cp:.2f} s) | ingest {t_ing:.2f} s ({ing_tp / 1e6:.0f} MB/s, CPU {cpu_ing:.2f} s, -> {out_bytes / 1e6:.1f} MB MCAP) "
                f"| ratio {ratios[-1]:.2f}"
            )
        print(f"[{mode} cache] ingest/cp throughput ratio (median of {args.repeats}): {statistics.median(ratios):.2f}  (target >= 0.50); "
              f"CPU per MB: cp {statistics.median(c for c, _ in cpu_ms):.2f} ms, ingest {statistics.median(i for _, i in cpu_ms):.2f} ms "
              f"(all threads / processes); load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    if args.workdir is None:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
