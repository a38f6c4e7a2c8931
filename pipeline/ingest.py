"""The ingest stage: nuScenes tables (+ Occ3D, + synthetic labels) -> one MCAP per scene + manifest.json.

For each selected scene (``--scenes``, then this shard's share):

1. plan the scene from the tables (:mod:`langocc.pipeline.nuscenes.scenes`) and stat every input file
   (:mod:`langocc.pipeline.ingest_inputs`; a missing file is a DataError before anything is written);
2. skip it when ``manifest.json`` already lists it with the same input fingerprint, schema and options and the
   MCAP is on disk with the recorded size;
3. otherwise write ``<scene>.mcap.tmp-<pid>`` in time order (:mod:`langocc.pipeline.ingest_scene`: file bytes
   read, checked and passed through), then fsync it, ``os.replace`` it to ``<scene>.mcap`` and update the manifest
   atomically (:mod:`langocc.pipeline.ingest_manifest`; with ``workers`` = 1 this last step runs on a background
   thread while the next scene is written; :meth:`Ingest.run` waits for it).

When the first scene is final, :meth:`Ingest.run` records its options as ``ingest_config.shard<i>.json`` in the
output folder. A DataError in a scene removes that scene's temp file and stops the run; scenes written before
stay listed. Shard assignment: :func:`~langocc.pipeline.formats.shards.shard_of` (independent of the scene
selection).
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Callable, Optional

from langocc.errors import DataError
from langocc.pipeline import mcap_writer
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.ingest_inputs import SceneInputs, canonical, load_instance_table, plan_record, resolve_inputs
from langocc.pipeline.ingest_manifest import MANIFEST, Finisher, finish_scene, read_manifest, remove_stale_temp_files
from langocc.pipeline.ingest_scene import SceneAssembly
from langocc.pipeline.mcap_writer import SceneMcapWriter
from langocc.pipeline.nuscenes.annotations import AnnotationIndex, boxes_digest
from langocc.pipeline.nuscenes.scenes import SceneIndex, plan_scene
from langocc.pipeline.nuscenes.splits import SplitResolver
from langocc.pipeline.nuscenes.tables import NuScenesTables

__all__ = ["CONFIG_RECORD", "MANIFEST", "Ingest", "IngestConfig", "IngestReport", "SceneResult", "read_manifest"]

log = logging.getLogger(__name__)

CONFIG_RECORD = "ingest_config.shard{shard_index}.json"
"""File name of the options a shard was ingested with (``vars(IngestConfig)`` as JSON), in the output folder."""
READ_THREADS_DEFAULT = 2 if (os.cpu_count() or 1) > 2 else 0
"""Reader threads per scene process: none on a machine of 1-2 cores (inputs are read on the writer's thread while
the kernel reads the next windows' files ahead; there, reader threads cost more CPU in contention than they
overlap), 2 where cores are to spare."""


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
    """MCAP chunk size in bytes (1 MiB: cheaper to build in Python than larger chunks)."""
    workers: int = 1
    """Scenes ingested in parallel (forked processes); each also uses ``read_threads`` reader threads, 1 writer
    thread and 1 thread that fsyncs finished scenes."""
    read_threads: int = READ_THREADS_DEFAULT
    """Threads that read and decode input files ahead of the writer (0: on the writer's own thread, with the
    kernel reading the next windows' files ahead: posix_fadvise WILLNEED). More threads overlap more work on idle
    cores but cost CPU in contention (GIL hand-offs, caches); default: :data:`READ_THREADS_DEFAULT`."""
    hash_inputs: bool = False
    """Also record ``input_sha256`` (sha256 over the content of every input file): reads nothing extra but costs
    ~0.9 ms of CPU per input MB, as much as ``cp`` spends in all, so it is opt-in. The skip check does not need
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


class Ingest:
    """Runs the ingest stage for one config (construct, then :meth:`run`)."""

    def __init__(self, cfg: IngestConfig):
        self.cfg = cfg
        self.tables = NuScenesTables(cfg.dataroot, cfg.version)
        self.tables.validate()
        self.index = SceneIndex(self.tables)
        self.splits = SplitResolver(cfg.dataroot, cfg.version)
        self.lidarseg = self.tables.lidarseg_by_sample_data()
        self.annotations = AnnotationIndex(self.tables)
        self.instance_table = load_instance_table(cfg.dataroot)
        if cfg.occ3d_dir is not None and not os.path.isdir(cfg.occ3d_dir):
            raise DataError(f"Occ3D folder {cfg.occ3d_dir} does not exist (expected <scene_name>/<sample_token>/labels.npz)")
        self.layout = mcap_writer.layout()
        self.assembly = SceneAssembly(self.tables.dataroot, self.layout, cfg.version, cfg.sweeps, cfg.read_threads)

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

        ``on_scene`` is called with each scene's result once the scene is final (also for the scenes finished
        before an error). The options are recorded (:data:`CONFIG_RECORD`) when the first scene is final, or at
        the end of a run that has no scene. The first DataError stops the run: scenes not started are cancelled,
        running ones finish (and are recorded), then the error is raised.
        """
        os.makedirs(self.cfg.out_dir, exist_ok=True)
        scenes = self.selected_scenes()
        report = IngestReport()
        recorded = False

        def completed(result: SceneResult) -> None:
            nonlocal recorded
            if not recorded:
                self._write_config_record()
                recorded = True
            report.results.append(result)
            if on_scene is not None:
                on_scene(result)

        if self.cfg.workers <= 1 or len(scenes) <= 1:
            self._run_here(scenes, completed)
        else:
            self._run_forked(scenes, completed)
            order = {s["name"]: i for i, s in enumerate(scenes)}
            report.results.sort(key=lambda r: order[r.scene_name])
        if not recorded:
            self._write_config_record()
        return report

    def _write_config_record(self) -> str:
        """Write ``ingest_config.shard<i>.json`` (the options, ``vars(cfg)``) atomically; returns its path."""
        path = os.path.join(self.cfg.out_dir, CONFIG_RECORD.format(shard_index=self.cfg.shard_index))
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(vars(self.cfg), f, indent=1)
        os.replace(tmp, path)
        return path

    def _run_here(self, scenes: list[dict], completed: Callable[[SceneResult], None]) -> None:
        """Ingest the scenes in this process, each finished on a background thread while the next is written."""
        with Finisher() as finisher:
            try:
                for scene in scenes:
                    finisher.add(self.ingest_scene(scene, finisher))
                    for result in finisher.finished():
                        completed(result)
            except BaseException:
                for result in finisher.settled():  # the scenes written before the error are final too
                    completed(result)
                raise
            for result in finisher.finished(wait=True):
                completed(result)

    def _run_forked(self, scenes: list[dict], completed: Callable[[SceneResult], None]) -> None:
        """Ingest the scenes in forked worker processes (results in completion order)."""
        global _FORKED_STAGE
        _FORKED_STAGE = self  # inherited by the forked workers (tables are shared copy-on-write)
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
                completed(result)
        _FORKED_STAGE = None
        if error is not None:
            raise error

    # ------------------------------------------------------------ one scene
    def _description(self, inputs: SceneInputs) -> dict:
        """Everything the MCAP depends on except file contents: layout id, options, plan, split, instances."""
        return {
            "schema": self.layout["id"],
            "version": self.cfg.version,
            "sweeps": self.cfg.sweeps,
            "occ3d": self.cfg.occ3d_dir is not None,
            "compression": self.cfg.compression,
            "chunk_size": self.cfg.chunk_size,
            "plan": plan_record(inputs.plan),
            "split": inputs.split,
            "instances": inputs.instances,
            "boxes": boxes_digest(inputs.boxes),
        }

    def ingest_scene(self, scene: dict, finisher: Optional[Finisher] = None) -> SceneResult:
        """Write one scene (or skip it when finished and unchanged). The temp file is fsync'ed, renamed and listed
        in the manifest before this returns, or, with a ``finisher``, by it on its thread (the result is then
        final once the finisher reports it)."""
        plan = plan_scene(self.index, scene, sweeps=self.cfg.sweeps)
        inputs = resolve_inputs(plan, self.tables.dataroot, self.lidarseg, self.instance_table, self.cfg.occ3d_dir,
                                self.splits, self.annotations)
        description = canonical(self._description(inputs))
        fingerprint = hashlib.sha256(description + canonical(inputs.stats)).hexdigest()
        out_name = f"{plan.scene_name}.mcap"
        out_path = os.path.join(self.cfg.out_dir, out_name)
        previous = self._unchanged_entry(plan.scene_name, out_path, fingerprint)
        if previous is not None:
            log.info("skip %s: finished and unchanged", plan.scene_name)
            return SceneResult(plan.scene_name, "skipped", previous)

        remove_stale_temp_files(out_path)
        tmp_path = f"{out_path}.tmp-{os.getpid()}"
        input_hash = hashlib.sha256(description) if self.cfg.hash_inputs else None
        writer = self._write_temp(tmp_path, inputs, input_hash)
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
        finish = functools.partial(finish_scene, tmp_path, out_path, self.cfg.out_dir, entry, self.cfg.version)
        if finisher is None:
            finish()
        else:
            finisher.submit(result, finish)
        return result

    def _unchanged_entry(self, scene_name: str, out_path: str, fingerprint: str) -> Optional[dict]:
        """The scene's manifest entry when its MCAP is finished and would be written the same now, else None."""
        previous = read_manifest(self.cfg.out_dir).get("scenes", {}).get(scene_name)
        if (
            previous is not None
            and previous.get("input_fingerprint") == fingerprint
            and previous.get("schema") == self.layout["id"]
            and os.path.isfile(out_path)
            and os.path.getsize(out_path) == previous.get("bytes")
            and (not self.cfg.hash_inputs or "input_sha256" in previous)
        ):
            return previous
        return None

    def _write_temp(self, tmp_path: str, inputs: SceneInputs, input_hash) -> SceneMcapWriter:
        """Write the scene's MCAP to ``tmp_path`` (removed again when anything fails); returns the finished writer."""
        writer = None
        try:
            with open(tmp_path, "wb") as f:
                writer = SceneMcapWriter(f, compression=self.cfg.compression, chunk_size=self.cfg.chunk_size)
                self.assembly.write(writer, inputs, input_hash)
                writer.finish()
        except BaseException:
            if writer is not None:
                writer.abort()
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp_path)
            raise
        return writer
