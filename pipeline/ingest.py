"""The ingest stage: nuScenes tables (+ Occ3D, + synthetic labels) -> one MCAP per scene + manifest.json.

For each selected scene (``--scenes``, then this shard's share):

1. plan the scene from the tables (:mod:`langocc.pipeline.nuscenes.scenes`) and stat every input file
   (a missing file is a DataError before anything is written);
2. skip it when ``manifest.json`` already lists it with the same input fingerprint, schema and options and the
   MCAP is on disk with the recorded size;
3. otherwise write ``<scene>.mcap.tmp-<pid>`` in time order (file bytes read, checked and passed through), then
   fsync it, ``os.replace`` it to ``<scene>.mcap`` and update the manifest atomically (with ``workers`` = 1 this
   last step runs on a background thread while the next scene is written; :meth:`Ingest.run` waits for it).

A DataError in a scene removes that scene's temp file and stops the run; scenes written before stay listed.
Shard assignment: ``int(sha1(scene_name)) % num_shards == shard_index`` (independent of the scene selection).
"""
from __future__ import annotations

import bisect
import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import multiprocessing
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Optional

import numpy as np

from langocc.errors import DataError
from langocc.pipeline import mcap_writer
from langocc.pipeline.mcap_writer import SceneMcapWriter
from langocc.pipeline.nuscenes import files
from langocc.pipeline.nuscenes.scenes import KeyframePlan, ScenePlan, SceneIndex, SensorSample, plan_scene
from langocc.pipeline.nuscenes.splits import SplitResolver
from langocc.pipeline.nuscenes.tables import NuScenesTables
from langocc.pipeline.records import LIDAR_NAME

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
READ_THREADS_DEFAULT = 2 if (os.cpu_count() or 1) > 2 else 0
"""Reader threads per scene process: none on a machine of 1-2 cores (inputs read on the writer's thread, the
kernel reading the next windows' files ahead: reader threads cost more CPU in contention than they overlap there;
benchmark, warm, 2 busy cores: ratio 0.50 / 0.55 with 2.8 / 2.4 ms CPU per MB for 0 threads against 0.50 / 0.45
with 3.2 / 3.3 ms for 1), 2 where cores are to spare (not measured: this project's machine has 2)."""
SYNTHETIC_DIR = "synthetic"
INSTANCE_TABLE = os.path.join(SYNTHETIC_DIR, "instances.json")


@dataclass
class IngestConfig:
    """Options of ``langocc ingest``."""

    dataroot: str
    """nuScenes dataroot (holds <version>/, samples/, sweeps/, lidarseg/)."""
    version: str
    """Table folder name, e.g. v1.0-trainval, v1.0-mini, v1.0-synth."""
    out_dir: str
    """Where <scene>.mcap and manifest.json go."""
    occ3d_dir: Optional[str] = None
    """Occ3D gts/ folder (<scene_name>/<sample_token>/labels.npz); None: no /occupancy/gt."""
    scenes: Optional[list[str]] = None
    """Scene names to ingest (default: all, in scene.json order)."""
    sweeps: bool = False
    """Also write the non-keyframe camera and LiDAR sample_data."""
    num_shards: int = 1
    shard_index: int = 0
    compression: str = "lz4"
    """Chunk compression (none | lz4 | zstd) of the Occ3D grid chunks and of packed chunks over 64 KiB (images
    and points are never compressed)."""
    chunk_size: int = 1024 * 1024
    """MCAP chunk size in bytes (1 MiB: cheaper to build in Python than larger chunks, measured)."""
    workers: int = 1
    """Scenes ingested in parallel (forked processes); each also uses ``read_threads`` reader threads, 1 writer
    thread and 1 thread that fsyncs finished scenes."""
    read_threads: int = READ_THREADS_DEFAULT
    """Threads that read and decode input files ahead of the writer (0: on the writer's own thread, with the
    kernel reading the next windows' files ahead: posix_fadvise WILLNEED). More threads overlap more work on idle
    cores but cost CPU in contention (GIL hand-offs, caches): measured on 2 busy cores, 0 / 1 / 2 threads took
    0.174 / 0.181 / 0.214 s CPU for the benchmark input (default: :data:`READ_THREADS_DEFAULT`)."""
    hash_inputs: bool = False
    """Also record ``input_sha256`` (sha256 over the content of every input file): reads nothing extra but costs
    ~0.9 ms of CPU per input MB, as much as ``cp`` spends in all, so it is opt-in. The skip check never needed
    it (it compares ``input_fingerprint``: table rows, options, each file's path, size and mtime) and the MCAP's
    own ``xxh3_128`` content hash is always recorded."""

    def __post_init__(self) -> None:
        if self.num_shards < 1 or not 0 <= self.shard_index < self.num_shards:
            raise ValueError(f"need 0 <= shard_index < num_shards, got {self.shard_index} / {self.num_shards}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.read_threads < 0:
            raise ValueError(f"read_threads must be >= 0, got {self.read_threads}")
        if self.compression not in mcap_writer.COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(mcap_writer.COMPRESSIONS)}")


@dataclass
class SceneResult:
    scene_name: str
    status: str  # "written" | "skipped"
    entry: dict


@dataclass
class IngestReport:
    results: list[SceneResult] = field(default_factory=list)

    @property
    def written(self) -> list[str]:
        return [r.scene_name for r in self.results if r.status == "written"]

    @property
    def skipped(self) -> list[str]:
        return [r.scene_name for r in self.results if r.status == "skipped"]


_FORKED_STAGE: Optional["Ingest"] = None


def _ingest_in_worker(scene_token: str) -> "SceneResult":
    stage = _FORKED_STAGE
    assert stage is not None, "workers are forked from Ingest.run"
    return stage.ingest_scene(stage.tables.get("scene", scene_token))


def shard_of(scene_name: str, num_shards: int) -> int:
    """Deterministic shard of a scene: sha1 of its name modulo the shard count."""
    return int(hashlib.sha1(scene_name.encode()).hexdigest(), 16) % num_shards


# ---------------------------------------------------------------------------- inputs of one scene
@dataclass
class _SceneInputs:
    """Absolute input paths of one scene, resolved and stat'ed before writing."""

    plan: ScenePlan
    split: str
    instances: Optional[list[dict]]
    instance_paths: dict[str, str]  # sample_data token -> synthetic instance file
    lidarseg_paths: dict[str, str]  # sample_data token -> lidarseg .bin
    occ_paths: dict[str, str]  # sample token -> labels.npz
    stats: list[tuple[str, int, int]]  # (path relative to its root, size, mtime_ns)


def _instance_path(dataroot: str, s: SensorSample) -> str:
    """synthetic/instances/<channel>/<stem>.png|.bin beside the nuScenes sample file."""
    base = os.path.basename(s.filename)
    stem = base.split(".", 1)[0]
    ext = ".png" if s.modality == "camera" else ".bin"
    return os.path.join(dataroot, SYNTHETIC_DIR, "instances", s.channel, stem + ext)


def _load_instance_table(dataroot: str) -> Optional[list[dict]]:
    path = os.path.join(dataroot, INSTANCE_TABLE)
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            table = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"malformed instance table {path}: {exc}") from None
    if isinstance(table, dict) and isinstance(table.get("instances"), list):
        table = table["instances"]
    if isinstance(table, dict):
        rows = []
        for key, row in table.items():
            if not isinstance(row, dict):
                raise DataError(f"malformed instance table {path}: entry {key} is not an object")
            rows.append({"id": int(key), **row} if "id" not in row else dict(row))
        table = rows
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise DataError(f"malformed instance table {path}: expected a list of objects or an id -> object map")
    return table


def _scene_instances(table: Optional[list[dict]], plan: ScenePlan) -> Optional[list[dict]]:
    if table is None:
        return None
    keys = ("scene", "scene_name", "scene_token")
    return [r for r in table if not any(k in r for k in keys) or any(r.get(k) in (plan.scene_name, plan.scene_token) for k in keys)]


def _relative(path: str, root: str) -> str:
    """``os.path.relpath(path, root)`` for a path joined under root, without relpath's cost (abspath of both)."""
    prefix = root.rstrip(os.sep) + os.sep
    rel = path[len(prefix):]
    if not path.startswith(prefix) or "//" in rel or f"{os.sep}." in os.sep + rel:
        return os.path.relpath(path, root)
    return rel


def _all_samples(plan: ScenePlan) -> list[SensorSample]:
    return [s for kf in plan.keyframes for s in kf.sensors.values()] + list(plan.sweeps)


# ---------------------------------------------------------------------------- the stage
class Ingest:
    """Runs the ingest stage for one config (construct, then :meth:`run`)."""

    def __init__(self, cfg: IngestConfig):
        self.cfg = cfg
        self.tables = NuScenesTables(cfg.dataroot, cfg.version)
        self.tables.validate()
        self.index = SceneIndex(self.tables)
        self.splits = SplitResolver(cfg.dataroot, cfg.version)
        self.lidarseg = self.tables.lidarseg_by_sample_data()
        self.instance_table = _load_instance_table(cfg.dataroot)
        if cfg.occ3d_dir is not None and not os.path.isdir(cfg.occ3d_dir):
            raise DataError(f"Occ3D folder {cfg.occ3d_dir} does not exist (expected <scene_name>/<sample_token>/labels.npz)")
        self.layout = mcap_writer.layout()

    def selected_scenes(self) -> list[dict]:
        """Scenes of --scenes (or all), in scene.json order, restricted to this shard."""
        by_name = self.tables.scene_by_name()
        if self.cfg.scenes:
            unknown = [n for n in self.cfg.scenes if n not in by_name]
            if unknown:
                raise DataError(f"unknown scene(s) {', '.join(unknown)}: not in {self.tables.table_path('scene')}")
            wanted = set(self.cfg.scenes)
            scenes = [r for r in self.tables.rows("scene") if r["name"] in wanted]
        else:
            scenes = list(self.tables.rows("scene"))
        return [r for r in scenes if shard_of(r["name"], self.cfg.num_shards) == self.cfg.shard_index]

    def run(self, on_scene: Optional[Callable[[SceneResult], None]] = None) -> IngestReport:
        """Ingest the selected scenes (``workers`` > 1: in forked processes, one scene each at a time).

        The first DataError stops the run: scenes not started are cancelled, running ones finish (and are
        recorded), then the error is raised.
        """
        os.makedirs(self.cfg.out_dir, exist_ok=True)
        scenes = self.selected_scenes()
        report = IngestReport()
        if self.cfg.workers <= 1 or len(scenes) <= 1:
            with _Finisher() as finisher:
                for scene in scenes:
                    finisher.add(self.ingest_scene(scene, finisher))
                    for result in finisher.finished():
                        report.results.append(result)
                        if on_scene is not None:
                            on_scene(result)
                for result in finisher.finished(wait=True):
                    report.results.append(result)
                    if on_scene is not None:
                        on_scene(result)
            return report
        global _FORKED_STAGE
        _FORKED_STAGE = self  # inherited by the forked workers (tables are shared copy-on-write)
        results: dict[str, SceneResult] = {}
        error: Optional[BaseException] = None
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=min(self.cfg.workers, len(scenes)), mp_context=ctx) as pool:
            futures = {pool.submit(_ingest_in_worker, scene["token"]): scene["name"] for scene in scenes}
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except BaseException as exc:  # noqa: BLE001 - re-raised below, after the running scenes finish
                    if error is None:
                        error = exc
                        for other in futures:
                            other.cancel()
                    continue
                results[result.scene_name] = result
                if on_scene is not None:
                    on_scene(result)
        _FORKED_STAGE = None
        if error is not None:
            raise error
        report.results = [results[s["name"]] for s in scenes]
        return report

    # ------------------------------------------------------------ one scene
    def _resolve_inputs(self, plan: ScenePlan) -> _SceneInputs:
        root = self.tables.dataroot
        synthetic = self.instance_table is not None
        instance_paths, lidarseg_paths, occ_paths, stats = {}, {}, {}, []

        def stat(path: str, rel_root: str, what: str) -> None:
            try:
                size, mtime = files.file_stat(path)
            except DataError:
                raise DataError(f"missing {what} {path}") from None
            stats.append((_relative(path, rel_root), size, mtime))

        keyframe_tokens = {s.sample_data_token for kf in plan.keyframes for s in kf.sensors.values()}
        for s in _all_samples(plan):
            stat(os.path.join(root, s.filename), root, f"file of sample_data {s.sample_data_token}:")
            if synthetic:
                p = _instance_path(root, s)
                if s.sample_data_token in keyframe_tokens or os.path.isfile(p):  # sweeps: only when present
                    stat(p, root, f"synthetic instance file of sample_data {s.sample_data_token}:")
                    instance_paths[s.sample_data_token] = p
            if s.channel == LIDAR_NAME and s.sample_data_token in keyframe_tokens and s.sample_data_token in self.lidarseg:
                p = os.path.join(root, self.lidarseg[s.sample_data_token]["filename"])
                stat(p, root, f"lidarseg file of sample_data {s.sample_data_token}:")
                lidarseg_paths[s.sample_data_token] = p
        if self.cfg.occ3d_dir is not None:
            for kf in plan.keyframes:
                p = os.path.join(self.cfg.occ3d_dir, plan.scene_name, kf.sample_token, "labels.npz")
                stat(p, self.cfg.occ3d_dir, f"Occ3D labels of sample {kf.sample_token}:")
                occ_paths[kf.sample_token] = p
        return _SceneInputs(
            plan=plan,
            split=self.splits.split_of(plan.scene_name),
            instances=_scene_instances(self.instance_table, plan),
            instance_paths=instance_paths,
            lidarseg_paths=lidarseg_paths,
            occ_paths=occ_paths,
            stats=stats,
        )

    def _description(self, inputs: _SceneInputs) -> dict:
        """Everything the MCAP depends on except file contents: layout id, options, plan, split, instances."""
        return {
            "schema": self.layout["id"],
            "version": self.cfg.version,
            "sweeps": self.cfg.sweeps,
            "occ3d": self.cfg.occ3d_dir is not None,
            "compression": self.cfg.compression,
            "chunk_size": self.cfg.chunk_size,
            "plan": _plan_record(inputs.plan),
            "split": inputs.split,
            "instances": inputs.instances,
        }

    def ingest_scene(self, scene: dict, finisher: Optional["_Finisher"] = None) -> SceneResult:
        """Write one scene (or skip it when finished and unchanged). The temp file is fsync'ed, renamed and listed
        in the manifest before this returns, or, with a ``finisher``, by it on its thread (the result is then
        final once the finisher reports it)."""
        plan = plan_scene(self.index, scene, sweeps=self.cfg.sweeps)
        inputs = self._resolve_inputs(plan)
        description = _canonical(self._description(inputs))
        fingerprint = hashlib.sha256(description + _canonical(inputs.stats)).hexdigest()
        out_name = f"{plan.scene_name}.mcap"
        out_path = os.path.join(self.cfg.out_dir, out_name)

        previous = read_manifest(self.cfg.out_dir).get("scenes", {}).get(plan.scene_name)
        if (
            previous is not None
            and previous.get("input_fingerprint") == fingerprint
            and previous.get("schema") == self.layout["id"]
            and os.path.isfile(out_path)
            and os.path.getsize(out_path) == previous.get("bytes")
            and (not self.cfg.hash_inputs or "input_sha256" in previous)
        ):
            log.info("skip %s: finished and unchanged", plan.scene_name)
            return SceneResult(plan.scene_name, "skipped", previous)

        _remove_stale_temp_files(out_path)
        tmp_path = f"{out_path}.tmp-{os.getpid()}"
        writer = None
        try:
            with open(tmp_path, "wb") as f:
                writer = SceneMcapWriter(f, compression=self.cfg.compression, chunk_size=self.cfg.chunk_size)
                input_hash = hashlib.sha256(description) if self.cfg.hash_inputs else None
                self._write_scene(writer, inputs, input_hash)
                writer.finish()
        except BaseException:
            if writer is not None:
                writer.abort()
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp_path)
            raise
        entry = {
            "file": out_name,
            "bytes": writer.n_bytes,
            "xxh3_128": writer.xxh3_128,
            **({"input_sha256": input_hash.hexdigest()} if input_hash is not None else {}),
            "input_fingerprint": fingerprint,
            "input_bytes": int(sum(s[1] for s in inputs.stats)),
            "n_keyframes": len(plan.keyframes),
            "n_messages": writer.n_messages,
            "split": inputs.split,
            "schema": self.layout["id"],
            "scene_token": plan.scene_token,
            "order": plan.order,
            "sweeps": self.cfg.sweeps,
            "occ3d": self.cfg.occ3d_dir is not None,
        }
        result = SceneResult(plan.scene_name, "written", entry)
        finish = functools.partial(_finish_scene, tmp_path, out_path, self.cfg.out_dir, entry, self.cfg.version)
        if finisher is None:
            finish()
        else:
            finisher.submit(result, finish)
        return result

    def _write_scene(self, w: SceneMcapWriter, inputs: _SceneInputs, input_hash) -> None:
        """Write the scene's records and messages; ``input_hash`` (None: not computed) receives the sha256 of every
        input file, in order."""
        plan = inputs.plan
        root = self.tables.dataroot
        ego = self.layout["frames"]["ego"]
        world = self.layout["frames"]["world"]

        entries = [self._keyframe_entry(plan, kf, inputs) for kf in plan.keyframes]
        has_occ = bool(inputs.occ_paths)
        w.add_metadata(
            "scene",
            {
                "schema": self.layout["id"],
                "scene_token": plan.scene_token,
                "scene_name": plan.scene_name,
                "log_token": plan.log_token,
                "location": plan.location,
                "description": plan.description,
                "split": inputs.split,
                "n_keyframes": len(plan.keyframes),
                "n_sweep_samples": len(plan.sweeps),
                "dataroot_version": self.cfg.version,
                "first_sample_token": plan.keyframes[0].sample_token,
                "last_sample_token": plan.keyframes[-1].sample_token,
                "sweeps": int(self.cfg.sweeps),
                "has_occ": int(has_occ),
            },
        )
        entry_json = [json.dumps(e, sort_keys=True) for e in entries]  # = json.dumps(entries, sort_keys=True) joined
        w.add_metadata("keyframes", {"json": "[" + ", ".join(entry_json) + "]"})
        if inputs.instances is not None:
            w.add_attachment("instances", json.dumps(inputs.instances, sort_keys=True).encode())
        if has_occ:
            w.register("occupancy")  # its chunks are built on the reader threads

        load = functools.partial(self._load, inputs, w, input_hash is not None)
        advise = functools.partial(self._advise, inputs)
        windows = self._write_windows(inputs, has_occ)
        for op, loaded in _prefetch(windows, load, lookahead=PREFETCH, threads=self.cfg.read_threads, advise=advise):
            kind, t_us, obj = op
            if loaded is not None:
                digests, payload = loaded
                for digest in digests:
                    input_hash.update(digest)
            if kind == "tf":
                transforms = [(world, ego, obj[0].ego_translation, obj[0].ego_rotation_wxyz)]
                transforms += [(ego, s.channel, s.sensor_translation, s.sensor_rotation_wxyz) for s in obj]
                w.write_tf(t_us, transforms)
            elif kind == "camera_info":
                w.write_camera_info(obj.channel, t_us, obj.camera_intrinsic, obj.width, obj.height)
            elif kind == "image":
                w.write_camera_image(obj.channel, t_us, payload)
            elif kind == "instance_image":
                w.write_instance_image(obj.channel, t_us, payload)
            elif kind == "lidar":
                w.write_lidar(t_us, payload)
            elif kind == "occ":
                w.write_chunk(payload)
            elif kind == "sample":
                w.write_sample(t_us, entry_json[obj.index].encode())

    def _write_windows(self, inputs: _SceneInputs, has_occ: bool) -> Iterator[list[tuple[str, int, object]]]:
        """The scene's messages in file order, one list per keyframe window: the packed ones in time order, then
        the images and points."""
        ops: list[tuple[str, int, object]] = []
        pending_raw: list[tuple[str, int, object]] = []
        current_window = 0
        for window, t_us, kind, obj in _events(inputs.plan, has_occ):
            if window != current_window:
                yield ops + pending_raw
                ops, pending_raw = [], []
                current_window = window
            if kind == "sensor" and obj.modality == "camera":
                ops.append(("camera_info", t_us, obj))
                pending_raw.append(("image", t_us, obj))
                if obj.sample_data_token in inputs.instance_paths:
                    pending_raw.append(("instance_image", t_us, obj))
            elif kind == "sensor":
                pending_raw.append(("lidar", t_us, obj))
            else:
                ops.append((kind, t_us, obj))
        yield ops + pending_raw

    def _input_files(self, inputs: _SceneInputs, op: tuple[str, int, object]) -> list[str]:
        """The input files an op reads (none for tf, camera_info, sample)."""
        kind, _, obj = op
        if kind == "image":
            return [os.path.join(self.tables.dataroot, obj.filename)]
        if kind == "instance_image":
            return [inputs.instance_paths[obj.sample_data_token]]
        if kind == "lidar":
            token = obj.sample_data_token
            return [os.path.join(self.tables.dataroot, obj.filename)] + [
                paths[token] for paths in (inputs.lidarseg_paths, inputs.instance_paths) if token in paths]
        if kind == "occ":
            return [inputs.occ_paths[obj.sample_token]]
        return []

    def _advise(self, inputs: _SceneInputs, ops: list) -> None:
        """Ask the kernel to start reading these ops' files now (posix_fadvise WILLNEED: asynchronous readahead,
        a no-op for files in the page cache), so a cold read overlaps the work on the windows before them."""
        for op in ops:
            for path in self._input_files(inputs, op):
                with contextlib.suppress(OSError):  # a missing file is reported by the read itself
                    fd = os.open(path, os.O_RDONLY)
                    try:
                        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
                    finally:
                        os.close(fd)

    def _load(self, inputs: _SceneInputs, w: SceneMcapWriter, hash_inputs: bool, op: tuple[str, int, object]):
        """Read, check and decode the inputs of one op on a prefetch thread.

        Returns None (no input file) or ``(digests, payload)``: the sha256 digest of each input file read (in a
        fixed order; the scene's input hash chains them; empty unless ``hash_inputs``) and what the writer needs
        (bytes passed through; an Occ3D grid as a finished, compressed chunk).
        """
        kind, t_us, obj = op
        root = self.tables.dataroot

        def digest(data) -> tuple:
            return (hashlib.sha256(data).digest(),) if hash_inputs else ()

        if kind in ("image", "instance_image"):
            if kind == "image":
                data = files.read_jpeg(os.path.join(root, obj.filename))
            else:
                data = files.read_png(inputs.instance_paths[obj.sample_data_token])
            return digest(data), data
        if kind == "lidar":
            raw = files.read_lidar_bin(os.path.join(root, obj.filename))
            n = len(raw) // (4 * files.LIDAR_POINT_DIMS)
            digests, labels = digest(raw), {}
            if obj.sample_data_token in inputs.lidarseg_paths:
                data, labels["lidarseg"] = _read_labels(inputs.lidarseg_paths[obj.sample_data_token], n, np.uint8, "lidarseg labels")
                digests += digest(data)
            if obj.sample_data_token in inputs.instance_paths:
                data, labels["instance"] = _read_labels(inputs.instance_paths[obj.sample_data_token], n, np.uint16, "synthetic point instance ids")
                digests += digest(data)
            return digests, mcap_writer.pack_lidar(raw, labels)
        if kind == "occ":
            data, arrays = files.read_occ3d(inputs.occ_paths[obj.sample_token])
            return digest(data), w.occupancy_chunk(t_us, arrays)
        return None

    def _keyframe_entry(self, plan: ScenePlan, kf: KeyframePlan, inputs: _SceneInputs) -> dict:
        sensors = {}
        for c, s in kf.sensors.items():
            sensors[c] = {
                "sample_data_token": s.sample_data_token,
                "timestamp_us": s.timestamp_us,
                "filename": s.filename,
                "width": s.width,
                "height": s.height,
                "has_instance": s.sample_data_token in inputs.instance_paths,
                "has_lidarseg": s.sample_data_token in inputs.lidarseg_paths,
            }
        lidar = kf.sensors.get(LIDAR_NAME)
        return {
            "scene_token": plan.scene_token,
            "scene_name": plan.scene_name,
            "sample_token": kf.sample_token,
            "index": kf.index,
            "timestamp_us": kf.timestamp_us,
            "occ_timestamp_us": lidar.timestamp_us if lidar is not None else kf.timestamp_us,
            "split": inputs.split,
            "has_occ": kf.sample_token in inputs.occ_paths,
            "sensors": sensors,
        }


def _read_labels(path: str, n: int, dtype, what: str) -> tuple[bytes, np.ndarray]:
    data = files.read_bytes(path, what)
    labels = np.frombuffer(data, dtype=dtype)
    if len(data) % np.dtype(dtype).itemsize or labels.shape[0] != n:
        raise DataError(f"{what} {path} has {len(data)} bytes; expected {n} {np.dtype(dtype).name} (one per LiDAR point)")
    return data, labels


PREFETCH = 3
"""Keyframe windows read ahead of the writer (threads: file reads, libdeflate, cv2, lz4 / zstd and hashing
release the GIL; without threads: the kernel's readahead of those windows' files)."""
_LOADED_KINDS = frozenset({"image", "instance_image", "lidar", "occ"})
"""Ops with input files; the others (tf, camera_info, sample) need no loading."""


def _prefetch(windows: Iterable[list], load: Callable, lookahead: int, threads: int = 1,
              advise: Optional[Callable[[list], None]] = None) -> Iterator[tuple]:
    """Yield ``(op, load(op))`` in order (None for ops without input files).

    ``threads`` > 0: the loads of up to ``lookahead`` later windows run on a thread pool, one task per window
    (one future per window, not per file: ~30 instead of ~420 hand-offs per 30 keyframes). ``threads`` = 0: each
    window is loaded on the caller's thread, after ``advise`` (kernel readahead) was called on the window
    ``lookahead`` ahead.
    """

    def load_window(ops: list) -> list:
        return [load(op) if op[0] in _LOADED_KINDS else None for op in ops]

    if threads == 0:
        ahead: deque = deque()
        for ops in windows:
            if advise is not None:
                advise(ops)
            ahead.append(ops)
            if len(ahead) > lookahead:
                ops0 = ahead.popleft()
                yield from zip(ops0, load_window(ops0))
        while ahead:
            ops0 = ahead.popleft()
            yield from zip(ops0, load_window(ops0))
        return
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ingest-read") as pool:
        pending: deque = deque()
        try:
            for ops in windows:
                pending.append((ops, pool.submit(load_window, ops)))
                while len(pending) > lookahead:
                    ops0, fut0 = pending.popleft()
                    yield from zip(ops0, fut0.result())
            while pending:
                ops0, fut0 = pending.popleft()
                yield from zip(ops0, fut0.result())
        finally:
            for _, fut0 in pending:
                fut0.cancel()


_KIND_ORDER = {"tf": 0, "sensor": 1, "occ": 2, "sample": 3}


def _events(plan: ScenePlan, has_occ: bool) -> Iterator[tuple[int, str, object]]:
    """Messages to write: per keyframe window, time-ordered (per timestamp: tf, sensors, occupancy, sample).

    Window k holds the times closer to keyframe k's sample time than to its neighbours'. Consumers write a
    window's packed messages before its raw images (the layout's chunk_groups); this generator only orders.
    """
    samples = _all_samples(plan)
    by_time: dict[int, list[SensorSample]] = {}
    for s in samples:
        by_time.setdefault(s.timestamp_us, []).append(s)
    kf_times = [kf.timestamp_us for kf in plan.keyframes]
    bounds = [(a + b) / 2 for a, b in zip(kf_times, kf_times[1:])]

    def window(t: int) -> int:
        return bisect.bisect_right(bounds, t)

    events: list[tuple[int, int, int, int, str, object]] = []
    for t, group in by_time.items():
        events.append((window(t), t, _KIND_ORDER["tf"], 0, "tf", group))
    for i, s in enumerate(samples):
        events.append((window(s.timestamp_us), s.timestamp_us, _KIND_ORDER["sensor"], i, "sensor", s))
    for kf in plan.keyframes:
        lidar = kf.sensors.get(LIDAR_NAME)
        t_occ = lidar.timestamp_us if lidar else kf.timestamp_us
        if has_occ:
            events.append((window(t_occ), t_occ, _KIND_ORDER["occ"], kf.index, "occ", kf))
        events.append((window(kf.timestamp_us), kf.timestamp_us, _KIND_ORDER["sample"], kf.index, "sample", kf))
    events.sort(key=lambda e: e[:4])
    for w, t, _, _, kind, obj in events:
        yield w, t, kind, obj


def _finish_scene(tmp_path: str, out_path: str, out_dir: str, entry: dict, version: str) -> None:
    """fsync the finished temp file, rename it into place, merge its manifest entry (the temp file is removed
    when any step fails)."""
    try:
        fd = os.open(tmp_path, os.O_RDONLY)
        try:
            os.fsync(fd)  # fsync flushes the file's pages whichever descriptor asks
        finally:
            os.close(fd)
        os.replace(tmp_path, out_path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp_path)
        raise
    update_manifest(out_dir, entry["file"].rsplit(".mcap", 1)[0], entry, version)
    log.info("wrote %s (%d keyframes, %.1f MB)", out_path, entry["n_keyframes"], entry["bytes"] / 1e6)


class _Finisher:
    """Finishes written scenes (:func:`_finish_scene`: fsync, rename, manifest) on one background thread, in
    order, while the caller writes the next scene (an fsync waits ~15-35 ms for the disk per scene; the manifest's
    as long again). Results come out of :meth:`finished` in the order they were added, each once its scene is
    final. Leaving the ``with`` block waits for every submitted scene, so scenes written before an error stay
    listed; the first error of a finishing step is raised by :meth:`finished` (or on leaving, when nothing else
    is being raised)."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ingest-finish")
        self._queue: deque = deque()  # (SceneResult, Future or None)

    def submit(self, result: SceneResult, finish: Callable[[], None]) -> None:
        """Queue a written scene's result with its finishing step."""
        self._queue.append((result, self._pool.submit(finish)))

    def add(self, result: SceneResult) -> None:
        """Queue the result of :meth:`Ingest.ingest_scene` (a no-op for one queued by :meth:`submit`)."""
        if not self._queue or self._queue[-1][0] is not result:
            self._queue.append((result, None))

    def finished(self, wait: bool = False) -> Iterator[SceneResult]:
        while self._queue and (wait or self._queue[0][1] is None or self._queue[0][1].done()):
            result, fut = self._queue.popleft()
            if fut is not None:
                fut.result()
            yield result

    def __enter__(self) -> "_Finisher":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._pool.shutdown(wait=True)
        if exc_type is None:
            for _, fut in self._queue:
                if fut is not None:
                    fut.result()


def _remove_stale_temp_files(out_path: str) -> None:
    """Delete ``<out_path>.tmp-<pid>`` files left by killed runs (pid not alive here; a scene has one writer)."""
    folder, name = os.path.split(out_path)
    for entry in os.listdir(folder or "."):
        if not entry.startswith(name + ".tmp-"):
            continue
        pid = entry.rsplit("-", 1)[-1]
        if pid.isdigit() and not _pid_alive(int(pid)):
            log.info("removing %s (left by an interrupted run)", entry)
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(folder, entry))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _plan_record(plan: ScenePlan) -> dict:
    """A JSON-able copy of a plan (what :func:`dataclasses.asdict` gives, without its deep copies)."""
    rec = dict(vars(plan))
    rec["keyframes"] = [{**vars(kf), "sensors": {c: vars(s) for c, s in kf.sensors.items()}} for kf in plan.keyframes]
    rec["sweeps"] = [vars(s) for s in plan.sweeps]
    return rec


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


# ---------------------------------------------------------------------------- manifest
def read_manifest(out_dir: str) -> dict:
    """The manifest of an MCAP folder ({} when there is none yet)."""
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.isfile(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"malformed manifest {path}: {exc}; delete it to re-ingest") from None


def _manifest_text(schema: str, version: str, scenes: dict) -> str:
    """manifest.json with one line per scene (json.dump with indent falls back to the pure-Python encoder, whose
    cost grows with the scene count on every update)."""
    lines = ",\n".join(f"  {json.dumps(name)}: {json.dumps(entry)}" for name, entry in scenes.items())
    return f'{{"schema": {json.dumps(schema)}, "dataroot_version": {json.dumps(version)}, "scenes": {{\n{lines}\n}}}}\n'


def update_manifest(out_dir: str, scene_name: str, entry: dict, version: str) -> None:
    """Merge one scene's entry into manifest.json under a file lock (shards may share out_dir), atomically."""
    path = os.path.join(out_dir, MANIFEST)
    with open(os.path.join(out_dir, ".manifest.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            manifest = read_manifest(out_dir) or {}
            scenes = dict(manifest.get("scenes", {}))
            scenes[scene_name] = entry
            ordered = dict(sorted(scenes.items(), key=lambda kv: (kv[1].get("order", 0), kv[0])))
            tmp = f"{path}.tmp-{os.getpid()}"
            with open(tmp, "w") as f:
                f.write(_manifest_text(mcap_writer.LAYOUT_NAME, version, ordered))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
