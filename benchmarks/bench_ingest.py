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

``--compare writers`` (or ``all``) compares the two MCAP record writers on the same payloads instead: every
record of the MCAPs one untimed ingest of the same input wrote (schemas, channels, metadata, attachments and each
chunk's messages, in file order) is written again, per repeat, by ``langocc``'s own record writer
(:class:`~langocc.pipeline.mcap_writer_records.McapFile`: packed chunks lz4 when over 64 KiB, images and points
uncompressed, each Occ3D grid a compressed chunk of its own; chunk and summary CRCs) and by
``mcap.writer.Writer`` (``compression`` lz4 for every chunk, ``enable_crcs=True``: chunk and summary CRCs), both
into the same threaded, hashing sink (:class:`~langocc.pipeline.mcap_writer_sink.BackgroundSink`) on a file on
the same disk, fsync'ed; the order alternates between repeats. Printed: the median time ratio official / own
(the own writer is kept when it is >= 1.3x faster), each contender's MB/s of payload and the output sizes.

``--compare read`` (or ``all``) measures what the reader's corruption checks cost: per repeat, the time to open
each scene MCAP and read all its keyframes (``mcap_reader.open_scene``, every check on) against the time of the
checks alone on the same files (footer, summary, chunk framing, metadata and attachment CRCs, and ``zlib.crc32``
over every chunk's uncompressed records, which ``mcap``'s reader computes with ``validate_crcs=True``).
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


def _recorded_records(mcap_dir: str) -> list[dict]:
    """Per scene MCAP of ``mcap_dir``: its header, schemas, channels, metadata, attachments and the messages of
    each chunk in file order, read with the official reader."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    from mcap.data_stream import ReadDataStream

    out = []
    for name in sorted(os.listdir(mcap_dir)):
        if not name.endswith(".mcap"):
            continue
        with open(os.path.join(mcap_dir, name), "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            chunks = []
            for ci in summary.chunk_indexes:
                f.seek(ci.chunk_start_offset + 1 + 8)
                chunk = Chunk.read(ReadDataStream(f))
                chunks.append((ci.compression, [r for r in breakup_chunk(chunk) if isinstance(r, Message)]))
            out.append({
                "header": reader.get_header(), "schemas": list(summary.schemas.values()),
                "channels": list(summary.channels.values()), "metadata": list(reader.iter_metadata()),
                "attachments": list(reader.iter_attachments()), "chunks": chunks,
            })
    return out


def _write_own(scene: dict, path: str, chunk_size: int, compression: str, layout: dict) -> int:
    """Write one recorded scene with langocc's record writer (as SceneMcapWriter drives it); returns file bytes."""
    from langocc.pipeline.mcap_writer_records import ChunkBuilder, McapFile
    from langocc.pipeline.mcap_writer_sink import BackgroundSink

    import re

    patterns = [(re.compile(re.escape(spec["topic"]).replace(r"\{camera\}", "[^/]+") + "$"), key, spec)
                for key, spec in layout["topics"].items()]
    groups = {}
    with open(path, "wb") as f:
        sink = BackgroundSink(f)
        out = McapFile(sink, chunk_size=chunk_size, profile=scene["header"].profile, library=scene["header"].library)
        for m in scene["metadata"]:
            out.add_metadata(m.name, m.metadata)
        for a in scene["attachments"]:
            out.add_attachment(a.name, a.media_type, a.data)
        for s in scene["schemas"]:
            out.register_schema(s.name, s.encoding, s.data)
        for c in scene["channels"]:
            out.register_channel(c.topic, c.message_encoding, c.schema_id)
            key, spec = next((k, v) for rx, k, v in patterns if rx.match(c.topic))
            groups[c.id] = "grid" if key == "occupancy" else spec.get("chunk_group", "packed")
        for _, messages in scene["chunks"]:
            for m in messages:
                group = groups[m.channel_id]
                if group == "grid":
                    b = ChunkBuilder()
                    b.add(m.channel_id, m.log_time, [m.data])
                    out.add_chunk(b.build(compression))
                else:
                    out.add_message(m.channel_id, m.log_time, [m.data], compression if group == "packed" else "")
        out.finish()
        sink.close()
        os.fsync(f.fileno())
    return os.path.getsize(path)


def _write_official(scene: dict, path: str, chunk_size: int, compression: str) -> int:
    """Write one recorded scene with ``mcap.writer.Writer`` (chunk CRCs on) into the same sink; returns file bytes."""
    from mcap.writer import CompressionType, Writer

    from langocc.pipeline.mcap_writer_sink import BackgroundSink

    kinds = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
    with open(path, "wb") as f:
        sink = BackgroundSink(f)
        w = Writer(sink, chunk_size=chunk_size, compression=kinds[compression], enable_crcs=True)
        w.start(profile=scene["header"].profile, library=scene["header"].library)
        for m in scene["metadata"]:
            w.add_metadata(m.name, m.metadata)
        for a in scene["attachments"]:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for s in scene["schemas"]:
            w.register_schema(s.name, s.encoding, s.data)
        for c in scene["channels"]:
            w.register_channel(c.topic, c.message_encoding, c.schema_id)
        for _, messages in scene["chunks"]:
            for m in messages:
                w.add_message(m.channel_id, m.log_time, m.data, m.publish_time)
        w.finish()
        sink.close()
        os.fsync(f.fileno())
    return os.path.getsize(path)


def compare_writers(work: str, mcap_dir: str, repeats: int, chunk_size: int, compression: str) -> None:
    """Time the own and the official MCAP writer on the records of ``mcap_dir`` (see the module docstring)."""
    import zlib

    from langocc.pipeline.mcap_writer import COMPRESSIONS, layout

    scenes = _recorded_records(mcap_dir)
    payload = sum(len(m.data) for sc in scenes for _, ms in sc["chunks"] for m in ms)
    lay = layout()
    out_dir = os.path.join(work, "writers")
    os.makedirs(out_dir, exist_ok=True)
    contenders = {
        "own": lambda sc, p: _write_own(sc, p, chunk_size, COMPRESSIONS[compression], lay),
        "official": lambda sc, p: _write_official(sc, p, chunk_size, compression),
    }
    times: dict[str, list[float]] = {k: [] for k in contenders}
    sizes: dict[str, int] = {}
    for r in range(repeats):
        order = list(contenders) if r % 2 == 0 else list(contenders)[::-1]
        for name in order:
            t = time.perf_counter()
            n = 0
            for i, sc in enumerate(scenes):
                n += contenders[name](sc, os.path.join(out_dir, f"{name}_{i}.mcap"))
            times[name].append(time.perf_counter() - t)
            sizes[name] = n
        print(f"[writers] repeat {r} ({' first, '.join(order)} second): own {times['own'][-1]:.3f} s | "
              f"official {times['official'][-1]:.3f} s | ratio official / own {times['official'][-1] / times['own'][-1]:.2f}")
    big = b"".join(m.data for _, ms in scenes[0]["chunks"] for m in ms)
    t = time.perf_counter()
    zlib.crc32(big)
    crc_gbps = len(big) / (time.perf_counter() - t) / 1e9
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"[writers] {len(scenes)} scene MCAPs, {payload / 1e6:.1f} MB of message payload: own {med['own']:.3f} s "
          f"({payload / med['own'] / 1e6:.0f} MB/s, {sizes['own'] / 1e6:.1f} MB out) | official {med['official']:.3f} s "
          f"({payload / med['official'] / 1e6:.0f} MB/s, {sizes['official'] / 1e6:.1f} MB out) | median ratio official / own "
          f"{med['official'] / med['own']:.2f} (own kept when >= 1.30); zlib.crc32 {crc_gbps:.1f} GB/s; load average "
          f"{os.getloadavg()[0]:.1f}")
    shutil.rmtree(out_dir)


def measure_read_checks(mcap_dir: str, repeats: int) -> None:
    """Time reading every keyframe against the integrity checks alone (see the module docstring)."""
    import zlib

    from mcap.reader import make_reader

    from langocc.pipeline.mcap_integrity import check_chunk_headers, read_attachments, read_footer, read_metadata
    from langocc.pipeline.mcap_reader import list_scenes, open_scene

    paths = list_scenes(mcap_dir)
    sizes = []
    for p in paths:
        with open(p, "rb") as f:
            sizes += [ci.uncompressed_size for ci in make_reader(f).get_summary().chunk_indexes]
    block = os.urandom(max(sizes))
    t_read, t_checks = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        for p in paths:
            with open_scene(p) as scene:
                for _ in scene.keyframes():
                    pass
        t_read.append(time.perf_counter() - t)
        t = time.perf_counter()
        for p in paths:
            with open(p, "rb") as f:
                read_footer(f, p)
                f.seek(0)
                summary = make_reader(f).get_summary()
                check_chunk_headers(f, summary, p, require_crcs=True)
                read_metadata(f, summary, p)
                read_attachments(f, summary, p)
        for n in sizes:
            zlib.crc32(memoryview(block)[:n])
        t_checks.append(time.perf_counter() - t)
    r, c = statistics.median(t_read), statistics.median(t_checks)
    print(f"[read] {len(paths)} scene MCAPs, {sum(os.path.getsize(p) for p in paths) / 1e6:.1f} MB ({sum(sizes) / 1e6:.1f} MB "
          f"of chunk records): reading every keyframe {r:.3f} s, of which the corruption checks {c:.3f} s "
          f"({100 * c / r:.1f} %; median of {repeats}); load average {os.getloadavg()[0]:.1f}")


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
    ap.add_argument("--compare", default="cp", choices=["cp", "writers", "read", "all"],
                    help="cp: ingest versus cp (default); writers: the own versus the official MCAP writer on the same "
                         "payloads; read: the cost of the reader's corruption checks; all")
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
    if args.compare in ("writers", "all"):
        compare_writers(work, probe, args.repeats, make_cfg(probe).chunk_size, args.compression)
    if args.compare in ("read", "all"):
        measure_read_checks(probe, args.repeats)
    shutil.rmtree(probe)
    if args.compare in ("writers", "read"):
        if args.workdir is None:
            shutil.rmtree(work)
        return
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
