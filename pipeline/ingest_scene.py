"""Write one scene's MCAP: its metadata, then every message in time order, one keyframe window at a time.

Per window: the packed messages (tf, camera_info, Occ3D grid chunks, boxes, /sample) in time order, then the raw ones
(camera and instance images, LiDAR points), so packed and raw chunks alternate as the layout's ``chunk_groups``
ask. Input files are read, checked and decoded ahead of the writer (:mod:`~langocc.pipeline.ingest_prefetch`);
image and point bytes are passed through.
"""
from __future__ import annotations

import bisect
import contextlib
import functools
import hashlib
import json
import os
from typing import Any, Iterator

import numpy as np

from langocc.errors import DataError
from langocc.pipeline import mcap_writer
from langocc.pipeline.ingest_inputs import SceneInputs, all_samples
from langocc.pipeline.ingest_prefetch import PREFETCH, prefetch
from langocc.pipeline.mcap_writer import SceneMcapWriter
from langocc.pipeline.nuscenes import files
from langocc.pipeline.nuscenes.scenes import KeyframePlan, ScenePlan, SensorSample
from langocc.pipeline.records import LIDAR_NAME


class SceneAssembly:
    """Writes scenes of one dataroot with a :class:`~langocc.pipeline.mcap_writer.SceneMcapWriter`.

    ``version``: the table folder (recorded in the metadata); ``sweeps``: whether the plans hold the sweeps;
    ``read_threads``: prefetch threads (0: inputs read on the writer's thread, kernel readahead ahead of it).
    """

    def __init__(self, dataroot: str, layout: dict[str, Any], version: str, sweeps: bool, read_threads: int):
        self.dataroot = dataroot
        self.layout = layout
        self.version = version
        self.sweeps = sweeps
        self.read_threads = read_threads

    def write(self, w: SceneMcapWriter, inputs: SceneInputs, input_hash) -> None:
        """Write the scene's records and messages; ``input_hash`` (None: not computed) receives the sha256 of every
        input file, in order."""
        ego = self.layout["frames"]["ego"]
        world = self.layout["frames"]["world"]
        has_occ = bool(inputs.occ_paths)
        entries = self._write_records(w, inputs, has_occ)
        load = functools.partial(self._load, inputs, w, input_hash is not None)
        advise = functools.partial(self._advise, inputs)
        windows = self._write_windows(inputs, has_occ)
        for op, loaded in prefetch(windows, load, lookahead=PREFETCH, threads=self.read_threads, advise=advise):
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
            elif kind == "boxes":
                w.write_boxes(t_us, inputs.boxes.get(obj.sample_token, []))
            elif kind == "sample":
                w.write_sample(t_us, entries[obj.index])

    def _write_records(self, w: SceneMcapWriter, inputs: SceneInputs, has_occ: bool) -> list[dict]:
        """The scene and keyframes metadata records and the instance table attachment; returns each keyframe's
        /sample entry."""
        plan = inputs.plan
        entries = [self._keyframe_entry(plan, kf, inputs) for kf in plan.keyframes]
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
                "dataroot_version": self.version,
                "first_sample_token": plan.keyframes[0].sample_token,
                "last_sample_token": plan.keyframes[-1].sample_token,
                "sweeps": int(self.sweeps),
                "has_occ": int(has_occ),
            },
        )
        entry_json = [json.dumps(e, sort_keys=True) for e in entries]  # = json.dumps(entries, sort_keys=True) joined
        w.add_metadata("keyframes", {"json": "[" + ", ".join(entry_json) + "]"})
        if inputs.instances is not None:
            w.add_attachment("instances", json.dumps(inputs.instances, sort_keys=True).encode())
        if has_occ:
            w.register("occupancy")  # its chunks are built on the reader threads
        return entries

    def _write_windows(self, inputs: SceneInputs, has_occ: bool) -> Iterator[list[tuple[str, int, object]]]:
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

    def _input_files(self, inputs: SceneInputs, op: tuple[str, int, object]) -> list[str]:
        """The input files an op reads (none for tf, camera_info, sample)."""
        kind, _, obj = op
        if kind == "image":
            return [os.path.join(self.dataroot, obj.filename)]
        if kind == "instance_image":
            return [inputs.instance_paths[obj.sample_data_token]]
        if kind == "lidar":
            token = obj.sample_data_token
            return [os.path.join(self.dataroot, obj.filename)] + [
                paths[token] for paths in (inputs.lidarseg_paths, inputs.instance_paths) if token in paths]
        if kind == "occ":
            return [inputs.occ_paths[obj.sample_token]]
        return []

    def _advise(self, inputs: SceneInputs, ops: list) -> None:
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

    def _load(self, inputs: SceneInputs, w: SceneMcapWriter, hash_inputs: bool, op: tuple[str, int, object]):
        """Read, check and decode the inputs of one op on a prefetch thread.

        Returns None (no input file) or ``(digests, payload)``: the sha256 digest of each input file read (in a
        fixed order; the scene's input hash chains them; empty unless ``hash_inputs``) and what the writer needs
        (bytes passed through; an Occ3D grid as a finished, compressed chunk).
        """
        kind, t_us, obj = op
        root = self.dataroot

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

    def _keyframe_entry(self, plan: ScenePlan, kf: KeyframePlan, inputs: SceneInputs) -> dict:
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


_KIND_ORDER = {"tf": 0, "sensor": 1, "occ": 2, "boxes": 3, "sample": 4}


def _events(plan: ScenePlan, has_occ: bool) -> Iterator[tuple[int, int, str, object]]:
    """(window, time, kind, object) of every message: per keyframe window, time-ordered (per timestamp: tf, sensors,
    occupancy, boxes, sample).

    Window k holds the times closer to keyframe k's sample time than to its neighbours'. Consumers write a
    window's packed messages before its raw images (the layout's chunk_groups); this generator only orders.
    """
    samples = all_samples(plan)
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
        events.append((window(kf.timestamp_us), kf.timestamp_us, _KIND_ORDER["boxes"], kf.index, "boxes", kf))
        events.append((window(kf.timestamp_us), kf.timestamp_us, _KIND_ORDER["sample"], kf.index, "sample", kf))
    events.sort(key=lambda e: e[:4])
    for w, t, _, _, kind, obj in events:
        yield w, t, kind, obj
