"""``langocc extract-features``: MCAP scenes -> teacher features + everything training needs -> the feature cache.

Per scene (one shard each), per keyframe, per camera: decode the JPEG (and the instance PNG for the oracle),
resize the image to the cache size (K scaled with :func:`langocc.geometry.scale_intrinsics`), project the LiDAR
keyframe points into the camera (:func:`~langocc.pipeline.feature_cache.rays.lidar_rays`), run the teacher, check
the map is finite, optionally reduce it (``normalize(m U)``), quantise it (int8 per cell) and append the row.

Three threads overlap the work: a *prefetch* thread reads the MCAP, decodes, resizes, re-encodes the cache JPEG,
projects rays and runs ``teacher.prepare``; the *main* thread runs ``teacher.forward``; a *writer* thread
quantises and writes the Arrow shard. Scenes are assigned to workers like ingest does (``--num-shards``,
``--shard-index``); finished scenes are skipped on a rerun (sidecar + checksum), and the manifest is written once
every scene of the MCAP dir has its shard whose bytes match its sidecar's checksum.

A run holds its share's lock on the output folder (:func:`~langocc.pipeline.locks.share_lock`): a second run of the
same share, or of another split of the scenes, is refused with one line; runs of other shares of one split share
the folder, and its setup (settings, ``SCHEMA.json``, text table) and the manifest are written under a short
folder lock.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import cv2
import numpy as np

from langocc.errors import ConfigError, DataError
from langocc.geometry import scale_intrinsics
from langocc.pipeline.feature_cache.encoding import quantize_int8
from langocc.pipeline.feature_cache.io import (
    checked_record, json_or_none, read_json, with_checksum, write_json_atomic,
)
from langocc.pipeline.feature_cache.rays import lidar_rays
from langocc.pipeline.feature_cache.schema import (
    CACHE_CONFIG, PROGRESS_DIR, SCHEMA_FILE, SCHEMA_VERSION, SHARD_DIR, TEXT_FILE, schema_document,
)
from langocc.pipeline.feature_cache.writer import (
    ShardWriter, shard_path, sidecar_path, write_manifest, write_text_table,
)
from langocc.pipeline.formats.shards import shard_of
from langocc.pipeline.locks import locked, remove_stale_temp_files, share_lock
from langocc.pipeline.records import CAMERA_NAMES
from langocc.pipeline.teachers import Teacher, TeacherView, build_teacher
from langocc.vocabulary import Vocabulary, load_vocabulary

log = logging.getLogger(__name__)

REDUCER_FILE = "reducer.pt"
"""Copy of the reducer a reduced cache was written with (free-text queries are reduced with it)."""
STAGE = "extract-features"
SETUP_LOCK = ".lock.setup"
"""Held while a run writes the folder's settings, text table or manifest."""


@dataclass
class ExtractConfig:
    """Options of ``langocc extract-features``."""

    mcap_dir: str
    """Folder of ``langocc ingest`` (scene MCAPs + manifest.json)."""
    out_dir: str
    """Cache folder to write (created)."""
    teacher: str = "oracle"
    """Teacher name (``oracle`` for synthetic worlds, ``maskclip`` for real images)."""
    teacher_options: dict = field(default_factory=dict)
    """Options of the teacher's config dataclass (OracleConfig / MaskCLIPConfig)."""
    image_size: tuple[int, int] = (256, 704)
    """(H, W) of the cached images (the model input size)."""
    jpeg_quality: int = 90
    """JPEG quality of the cached images."""
    min_depth: float = 1.0
    """Rays: LiDAR points closer than this camera depth (m) are dropped."""
    max_depth: Optional[float] = None
    """Rays: optional far limit (m)."""
    reducer: Optional[str] = None
    """Reducer file (``langocc fit-reducer``): write an L'-dim cache."""
    vocabulary: Optional[str] = None
    """Vocabulary YAML (default: the paper's)."""
    num_shards: int = 1
    """Split the scenes over this many workers (same rule as ingest)."""
    shard_index: int = 0
    """This worker's share."""
    batch_size: int = 6
    """Images per teacher forward."""
    prefetch: int = 4
    """Keyframes decoded ahead of the forward pass."""

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)
        if not 0 <= self.shard_index < self.num_shards:
            raise ConfigError(f"--shard-index {self.shard_index} must be in 0..{self.num_shards - 1}")
        if min(self.image_size) < 8:
            raise ConfigError(f"--image-size {self.image_size} is too small")
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size {self.batch_size}: images per teacher forward must be >= 1")
        if self.prefetch < 1:
            raise ConfigError(f"prefetch {self.prefetch}: keyframes decoded ahead must be >= 1")


@dataclass
class ExtractReport:
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    manifest: Optional[str] = None  # path, once every scene is complete
    images: int = 0
    seconds: float = 0.0
    forward_seconds: float = 0.0  # time spent inside teacher.forward
    pipeline_seconds: float = 0.0  # wall time of the threaded read/forward/write loop (no setup, no text table)


def scene_name_of(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def assigned(names: list[str], num_shards: int, shard_index: int) -> list[str]:
    """Scenes of this worker: ingest's rule (:func:`~langocc.pipeline.formats.shards.shard_of`)."""
    return [n for n in names if num_shards == 1 or shard_of(n, num_shards) == shard_index]


def _cache_config(cfg: ExtractConfig, teacher: Teacher, reducer, vocab: Vocabulary) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "teacher": {"id": teacher.teacher_id, "version": teacher.version, "feature_dim": teacher.feature_dim,
                    "config": teacher.config_dict()},
        "feature_dim": reducer.dim if reducer else teacher.feature_dim,
        "reducer_id": reducer.reducer_id if reducer else None,
        "reducer": ({**reducer.to_json(), "file": REDUCER_FILE,
                     "path": os.path.abspath(os.path.join(cfg.out_dir, REDUCER_FILE))} if reducer else None),
        "image_size": list(cfg.image_size),
        "vocabulary_hash": vocab.content_hash(),
        "extraction": {"jpeg_quality": cfg.jpeg_quality, "min_depth": cfg.min_depth, "max_depth": cfg.max_depth,
                       "mcap_dir": os.path.abspath(cfg.mcap_dir)},
    }


def _decode_rgb(jpeg: bytes, what: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{what}: camera JPEG does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _decode_instances(png: Optional[bytes], what: str) -> Optional[np.ndarray]:
    if png is None:
        return None
    ids = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if ids is None or ids.ndim != 2:
        raise DataError(f"{what}: instance PNG does not decode to a single-channel image")
    return ids


# ---------------------------------------------------------------------------------------------- threads
_END = object()


class _Worker(threading.Thread):
    """Runs ``fn(put)``; ``put`` blocks on a bounded queue; errors are kept and re-raised by the consumer."""

    def __init__(self, fn: Callable, maxsize: int, name: str):
        super().__init__(name=name, daemon=True)
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.fn = fn
        self.error: Optional[BaseException] = None
        self.stop = threading.Event()

    def put(self, item) -> None:
        while not self.stop.is_set():
            try:
                self.q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue
        raise _Stopped()

    def run(self) -> None:
        try:
            self.fn(self.put)
        except _Stopped:
            pass
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer thread
            self.error = exc
        finally:
            # the end marker must reach a consumer that is slow to drain a full queue (a loaded machine): wait for
            # room as long as it reads; only a consumer that has stopped reading (stop set) goes without it
            while True:
                try:
                    self.q.put(_END, timeout=0.1)
                    break
                except queue.Full:
                    if self.stop.is_set():
                        break

    def items(self) -> Iterator[Any]:
        while True:
            item = self.q.get()
            if item is _END:
                if self.error is not None:
                    raise self.error
                return
            yield item


class _Stopped(Exception):
    pass


# ---------------------------------------------------------------------------------------------- extraction
class FeatureExtraction:
    """One extraction run (see module docstring). ``run()`` returns an :class:`ExtractReport`."""

    def __init__(self, cfg: ExtractConfig, teacher: Optional[Teacher] = None,
                 on_images: Optional[Callable[[int], None]] = None):
        self.cfg = cfg
        from langocc.pipeline.mcap_reader import list_scenes

        self.scene_paths = list_scenes(cfg.mcap_dir)
        self.vocab = load_vocabulary(cfg.vocabulary)
        self.reducer = None
        if cfg.reducer:
            from langocc.reducer import Reducer

            self.reducer = Reducer.load(cfg.reducer)
        self.teacher = teacher or build_teacher(cfg.teacher, **dict(cfg.teacher_options))
        if self.reducer is not None:
            self.reducer.check_input(self.teacher.teacher_id, self.teacher.feature_dim, "teacher's features")
        self.out = Path(cfg.out_dir)
        self.on_images = on_images
        self.cache_config = _cache_config(cfg, self.teacher, self.reducer, self.vocab)
        self._verified: dict = {}

    # -- setup -------------------------------------------------------------------------------------------------
    def lock(self):
        """This run's lock on the output folder (held by :meth:`run`; a command may take it earlier)."""
        return share_lock(self.out, STAGE, self.cfg.num_shards, self.cfg.shard_index)

    def _prepare_dir(self) -> None:
        (self.out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
        (self.out / PROGRESS_DIR).mkdir(parents=True, exist_ok=True)
        with locked(self.out / SETUP_LOCK):
            self._prepare_files()

    def _prepare_files(self) -> None:
        schema_path = self.out / SCHEMA_FILE
        doc = schema_document()
        if not (schema_path.is_file() and json_or_none(schema_path) == doc):
            write_json_atomic(schema_path, doc)
        path = self.out / CACHE_CONFIG
        if path.is_file():
            old = read_json(path, "cache settings")
            new = json.loads(json.dumps(self.cache_config))
            keep = ("feature_dim", "reducer_id", "image_size", "vocabulary_hash", "schema_version")
            diff = [k for k in keep if old.get(k) != new.get(k)]
            diff += [f"teacher {k}" for k in ("id", "version")
                     if dict(old.get("teacher") or {}).get(k) != new["teacher"].get(k)]
            if diff:
                raise ConfigError(f"{self.out} holds a cache written with other settings ({', '.join(diff)} differ); "
                                  "use a new --out folder")
        else:
            write_json_atomic(path, self.cache_config)
        if self.reducer is not None and not (self.out / REDUCER_FILE).is_file():
            self.reducer.save(self.out / REDUCER_FILE)  # queries of a reduced cache need U
        text_path = self.out / TEXT_FILE
        if self._text_record() is None:
            emb = self.teacher.encode_text(self.vocab.prompts)
            if self.reducer is not None:
                emb = self.reducer.reduce(emb)
            if not np.isfinite(emb).all():
                raise DataError(f"teacher {self.teacher.teacher_id}: non-finite text embeddings")
            rec = write_text_table(text_path, self.vocab.prompts, self.vocab.prompt_class_names,
                                   self.vocab.prompt_occ3d_indices, emb, self.teacher.teacher_id,
                                   self.cache_config["reducer_id"], self.vocab.content_hash())
            write_json_atomic(text_path.with_name(TEXT_FILE + ".json"), with_checksum(rec))

    def _text_record(self) -> Optional[dict]:
        """The text table's sidecar when the table matches it, else None (the table is then rewritten)."""
        path = self.out / TEXT_FILE
        return checked_record(path, path.with_name(TEXT_FILE + ".json"))

    def _done(self, name: str) -> Optional[dict]:
        """The sidecar of a complete shard (the shard's size and checksum match it; checked once per run and file
        state), else None."""
        side = sidecar_path(self.out, name)
        shard = shard_path(self.out, name)
        if not (side.is_file() and shard.is_file()):
            return None
        st = shard.stat()
        key = (name, st.st_size, st.st_mtime_ns, st.st_ino, side.stat().st_mtime_ns)
        if key in self._verified:
            return self._verified[key]
        rec = checked_record(shard, side)
        if rec is not None:
            self._verified[key] = rec
        return rec

    # -- stages ------------------------------------------------------------------------------------------------
    def _produce(self, names: list[str], put) -> None:
        """Prefetch thread: per keyframe, the camera rows (without features) and the teacher's prepared inputs."""
        from langocc.pipeline.mcap_reader import open_scene

        H, W = self.cfg.image_size
        paths = {scene_name_of(p): p for p in self.scene_paths}
        for name in names:
            with open_scene(paths[name]) as scene:
                info = scene.info
                if info.scene_name != name:
                    raise DataError(f"{paths[name]}: file name says scene {name}, metadata says {info.scene_name}")
                self.teacher.begin_scene(info)
                put(("scene", info))
                n_kf = 0
                for kf in scene.keyframes():
                    put(("keyframe", self._keyframe_inputs(kf, paths[name], H, W)))
                    n_kf += 1
                put(("end", (info, n_kf)))

    def _keyframe_inputs(self, kf, mcap_path: str, H: int, W: int) -> tuple[list[dict], list[Any]]:
        if kf.lidar is None:
            raise DataError(f"{mcap_path}: keyframe {kf.sample_token} has no LIDAR_TOP sweep (rays need it)")
        rows, prepared = [], []
        for cam_index, cam_name in enumerate(CAMERA_NAMES):
            cam = kf.cameras.get(cam_name)
            if cam is None:
                continue
            what = f"{os.path.basename(mcap_path)} sample {kf.sample_token} {cam_name}"
            rgb = _decode_rgb(cam.jpeg, what)
            ids = _decode_instances(cam.instance_png, what)
            if self.teacher.requires_instances and ids is None:
                raise DataError(f"{what}: no instance image; the {self.teacher.name} teacher works only on "
                                "synthetic worlds (ingest them with their synthetic/instances)")
            oh, ow = rgb.shape[:2]
            small = rgb if (oh, ow) == (H, W) else cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            assert ok
            K = scale_intrinsics(cam.K, W / ow, H / oh)
            uv, depth, idx = lidar_rays(kf.lidar.points, kf.lidar.T_world_ego, kf.lidar.T_ego_lidar, cam.T_world_ego,
                                        cam.T_ego_cam, K, (H, W), self.cfg.min_depth, self.cfg.max_depth)
            rows.append({
                "scene_name": kf.scene_name, "scene_token": kf.scene_token, "split": kf.split,
                "sample_token": kf.sample_token, "keyframe_index": kf.index, "keyframe_timestamp_us": kf.timestamp_us,
                "camera": cam_name, "cam_index": cam_index, "sample_data_token": cam.sample_data_token,
                "cam_timestamp_us": cam.timestamp_us, "image_jpeg": jpeg.tobytes(), "image_height": H,
                "image_width": W, "orig_height": oh, "orig_width": ow, "K": K, "T_world_ego": cam.T_world_ego,
                "T_ego_cam": cam.T_ego_cam, "T_world_ego_lidar": kf.lidar.T_world_ego, "ray_uv": uv,
                "ray_depth": depth, "ray_point_index": idx, "gt_mcap": os.path.basename(mcap_path),
                "gt_sample_token": kf.sample_token,
            })
            view = TeacherView(image=rgb, key=f"{kf.scene_name}/{kf.sample_token}/{cam_name}", instance_ids=ids)
            prepared.append(self.teacher.prepare(view))
        return rows, prepared

    def _consume(self, items, put, report: ExtractReport) -> None:
        """Main thread: teacher forward per keyframe, checks, reduction; hands rows + maps to the writer."""
        bs = self.cfg.batch_size
        for kind, payload in items:
            if kind != "keyframe":
                put((kind, payload))
                continue
            rows, prepared = payload
            maps = []
            t0 = time.perf_counter()
            for i in range(0, len(prepared), bs):
                maps.append(self.teacher.forward(prepared[i:i + bs]))
            report.forward_seconds += time.perf_counter() - t0
            fmaps = np.concatenate(maps, 0) if maps else np.zeros((0, 1, 1, self.teacher.feature_dim), np.float32)
            for row, fmap in zip(rows, fmaps):
                if not np.isfinite(fmap).all():
                    raise DataError(f"scene {row['scene_name']} sample {row['sample_token']} {row['camera']}: the "
                                    f"teacher produced NaN/inf features; nothing written for this scene")
            if self.reducer is not None:
                fmaps = self.reducer.reduce(fmaps)
            put(("keyframe", (rows, fmaps)))
            report.images += len(rows)
            if self.on_images:
                self.on_images(len(rows))

    def _write(self, items, report: ExtractReport) -> None:
        """Writer thread: quantise maps, write one record batch per keyframe, close the shard at scene end."""
        writer: Optional[ShardWriter] = None
        teacher_id, L, rid = self.teacher.teacher_id, self.cache_config["feature_dim"], self.cache_config["reducer_id"]
        try:
            for kind, payload in items:
                if kind == "scene":
                    writer = ShardWriter(shard_path(self.out, payload.scene_name), teacher_id, L, rid)
                elif kind == "keyframe":
                    rows, fmaps = payload
                    for row, fmap in zip(rows, fmaps):
                        codes, scales = quantize_int8(fmap)
                        row["feat_h"], row["feat_w"] = int(fmap.shape[0]), int(fmap.shape[1])
                        row["feat_codes"] = codes.tobytes()
                        row["feat_scales"] = scales.reshape(-1)
                    writer.write_keyframe(rows)
                else:  # end of scene
                    info, n_kf = payload
                    rec = writer.close()
                    writer = None
                    rec.update({"file": f"{SHARD_DIR}/{info.scene_name}.arrow", "scene_name": info.scene_name,
                                "scene_token": info.scene_token, "split": info.split, "n_keyframes": n_kf})
                    write_json_atomic(sidecar_path(self.out, info.scene_name), with_checksum(rec))
                    report.written.append(info.scene_name)
        finally:
            if writer is not None:
                writer.abort()

    # -- run ---------------------------------------------------------------------------------------------------
    def todo(self) -> tuple[list[str], list[str]]:
        """(scenes of this worker still to extract, scenes of this worker already complete)."""
        mine = assigned([scene_name_of(p) for p in self.scene_paths], self.cfg.num_shards, self.cfg.shard_index)
        done = [n for n in mine if self._done(n) is not None]
        return [n for n in mine if n not in done], done

    def run(self) -> ExtractReport:
        with self.lock():
            return self._run()

    def _run(self) -> ExtractReport:
        t_start = time.perf_counter()
        self._prepare_dir()
        todo, done = self.todo()
        report = ExtractReport(skipped=done)
        for name in todo:  # leftovers of an interrupted run of this scene (a live writer's temp file is kept)
            remove_stale_temp_files(shard_path(self.out, name))
            sidecar_path(self.out, name).unlink(missing_ok=True)
        if todo:
            producer = _Worker(lambda put: self._produce(todo, put), self.cfg.prefetch, "extract-prefetch")
            write_q: queue.Queue = queue.Queue(maxsize=self.cfg.prefetch)
            write_error: list[BaseException] = []

            def write_loop():
                try:
                    self._write(iter(write_q.get, _END), report)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                    write_error.append(exc)
                    producer.stop.set()

            def put_to_writer(item):
                while not write_error:
                    try:
                        write_q.put(item, timeout=0.1)
                        return
                    except queue.Full:
                        continue
                raise _Stopped()

            writer_thread = threading.Thread(target=write_loop, name="extract-writer", daemon=True)
            t_loop = time.perf_counter()
            producer.start()
            writer_thread.start()
            try:
                self._consume(producer.items(), put_to_writer, report)
            except _Stopped:
                pass
            finally:
                producer.stop.set()
                # the writer finishes complete scenes and aborts (deletes) a partial shard when it reads _END
                while writer_thread.is_alive():
                    try:
                        write_q.put(_END, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                writer_thread.join()
                producer.join(timeout=5.0)
                report.pipeline_seconds = time.perf_counter() - t_loop
            if write_error:
                raise write_error[0]
        report.seconds = time.perf_counter() - t_start
        report.manifest = self.maybe_write_manifest()
        return report

    def maybe_write_manifest(self) -> Optional[str]:
        """Write manifest.json if every scene of the MCAP dir has a complete shard (its bytes match its sidecar's
        checksum: a changed or corrupt shard is never sealed); returns its path or None."""
        with locked(self.out / SETUP_LOCK):
            records = []
            for p in self.scene_paths:
                rec = self._done(scene_name_of(p))
                if rec is None:
                    return None
                records.append(rec)
            text = self._text_record()
            if text is None:
                raise DataError(f"{self.out / TEXT_FILE}: differs from its sidecar (file corrupt or changed); rerun "
                                "`langocc extract-features` to rewrite it")
            return str(write_manifest(self.out, self.cache_config, records,
                                      {k: v for k, v in text.items() if k != "checksum"}))


def run_extraction(cfg: ExtractConfig, teacher: Optional[Teacher] = None,
                   on_images: Optional[Callable[[int], None]] = None) -> ExtractReport:
    """Extract features for this worker's scenes; see :class:`FeatureExtraction`."""
    return FeatureExtraction(cfg, teacher=teacher, on_images=on_images).run()
