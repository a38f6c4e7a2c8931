"""``langocc query``: the similarity of every voxel of one keyframe to any text, as PNGs and a Foxglove MCAP.

``similarity(v) = cos(f_v, t)`` with f_v the model's language feature of voxel v and t the text embedded by the
cache's teacher (templates averaged, reduced like the model; :class:`langocc.pipeline.eval_text.TextSpace`).
Voxels with density < tau count as free and are not drawn.

Outputs (``OUT/<slug>`` for each text):

* ``<slug>_bev.png``: column-wise maximum similarity of occupied voxels, bird's-eye view;
* ``<slug>_<CAMERA>.png``: occupied voxels seen through the camera, over its image (perspective view);
* ``<slug>.npz``: similarity and density volumes [X, Y, Z] and the grid;
* ``query.mcap`` (all texts): a foxglove.VoxelGrid per text on ``/query/<slug>`` in frame ``base_link``
  (fields ``similarity`` float32 (NaN where free), ``density`` float32 and ``red, green, blue, alpha`` uint8 of the
  turbo colour map, alpha 0 where free: choose "RGBA (separate fields)" colouring in Foxglove to show only
  occupied voxels), the keyframe's six camera images with calibration, and ``/tf`` base_link -> camera.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from langocc.config import GridConfig
from langocc.errors import DataError
from langocc.geometry import matrix_to_quat_wxyz
from langocc.pipeline.eval_scoring import text_similarity

QUERY_TOPIC = "/query/{slug}"


@dataclass
class QueryResult:
    sample_token: str
    scene_name: str
    texts: list[str]
    similarity: dict[str, np.ndarray]  # text -> (X, Y, Z) float32 cosine similarity
    density: np.ndarray  # (X, Y, Z)
    grid: GridConfig
    files: dict[str, str] = field(default_factory=dict)


def slugify(text: str, max_len: int = 40) -> str:
    """File-name-safe form of a text: lower case, runs of other characters -> '_'."""
    s = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")
    return (s[:max_len].rstrip("_") or "query")


def find_keyframe(cache, sample_token: str):
    """(CachedScene, CachedKeyframe) of a sample token; DataError naming the cache if absent."""
    for entry in cache.scenes():
        scene = cache.load_scene(entry)
        for kf in scene.keyframes:
            if kf.sample_token == sample_token:
                return scene, kf
    raise DataError(f"sample {sample_token} is not in the feature cache {cache.cache_dir}")


@torch.no_grad()
def voxel_similarity(outputs, text_embeddings: np.ndarray) -> np.ndarray:
    """(Q, X, Y, Z) cosine similarity of every voxel feature of ``outputs`` (batch 0) to each text (Q, L)."""
    feats = outputs.features[0]  # (L, X, Y, Z)
    L = feats.shape[0]
    flat = feats.reshape(L, -1).T
    sims = text_similarity(flat, torch.from_numpy(np.asarray(text_embeddings, dtype=np.float32)))
    return sims.T.reshape(-1, *feats.shape[1:]).cpu().numpy().astype(np.float32)


def run_query(
    checkpoint: Path,
    cache_dir: Path,
    sample_token: str,
    texts: Sequence[str],
    out_dir: Path,
    tau: float = 0.1,
    device: str = "cpu",
    camera: str = "CAM_FRONT",
    write_mcap: bool = True,
    reducer: Optional[Path] = None,
) -> QueryResult:
    """Query one keyframe with one or more texts; writes the PNGs, volumes and the MCAP (see module doc)."""
    from langocc.pipeline.eval_inference import load_for_inference, predict_keyframe
    from langocc.pipeline.eval_text import TextSpace
    from langocc.pipeline.feature_cache import FeatureCache
    from langocc.pipeline.formats.model_input import input_keyframes
    from langocc.pipeline.viz import save_query_bev, save_query_perspective

    texts = [t for t in texts if t.strip()]
    if not texts:
        raise ValueError("give at least one non-empty query text")
    model, cfg, state = load_for_inference(checkpoint, device)
    cache = FeatureCache(cache_dir)
    space = TextSpace(cache, state, int(model.feature_dim), reducer)
    scene, kf = find_keyframe(cache, sample_token)
    kf, *previous = input_keyframes(scene.keyframes, [k.sample_token for k in scene.keyframes].index(kf.sample_token),
                                   cfg.data.num_input_frames)
    outputs = predict_keyframe(model, cfg, kf, device, previous)
    emb = space.model_text(texts)
    sims = voxel_similarity(outputs, emb)
    density = outputs.density[0].cpu().numpy().astype(np.float32)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cams = {c.name: c for c in kf.cameras}
    if camera not in cams:
        raise ValueError(f"camera {camera!r} not in the keyframe (cameras: {sorted(cams)})")
    cam = cams[camera]
    from langocc.rendering import camera_to_reference

    T_ego0_cam = camera_to_reference(kf.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
    result = QueryResult(sample_token, scene.scene_name, list(texts), {}, density, cfg.grid)
    slugs = _unique_slugs(texts)
    for text, slug, sim in zip(texts, slugs, sims):
        result.similarity[text] = sim
        result.files[f"{slug}_bev"] = str(save_query_bev(sim, density, tau, out_dir / f"{slug}_bev.png", text, cfg.grid.bounds))
        result.files[f"{slug}_{camera}"] = str(save_query_perspective(
            sim, density, tau, cfg.grid, cam.image, cam.K, T_ego0_cam, out_dir / f"{slug}_{camera}.png", text, camera))
        npz = out_dir / f"{slug}.npz"
        _atomic_npz(npz, similarity=sim, density=density, bounds=np.asarray(cfg.grid.bounds), shape=np.asarray(cfg.grid.shape), text=np.asarray(text))
        result.files[f"{slug}_npz"] = str(npz)
    if write_mcap:
        result.files["mcap"] = str(write_query_mcap(out_dir / "query.mcap", kf, dict(zip(slugs, sims)), density, cfg.grid, tau))
    return result


def _unique_slugs(texts: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for t in texts:
        s = slugify(t)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.append(s if n == 0 else f"{s}_{n}")
    return out


def _atomic_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def voxel_grid_message(similarity: np.ndarray, density: np.ndarray, grid: GridConfig, tau: float, t_us: int):
    """foxglove.VoxelGrid of a similarity volume (X, Y, Z) in base_link; cell order [z, y, x] as the ingest layout.

    Fields per cell (stride 12): similarity float32 (NaN where density < tau), density float32, red, green,
    blue, alpha uint8 (turbo colour map over the occupied voxels' similarity range; alpha 0 where free).
    """
    import matplotlib

    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
    from google.protobuf.timestamp_pb2 import Timestamp

    X, Y, Z = grid.shape
    occ = density >= tau
    vals = similarity[occ]
    lo, hi = (float(np.percentile(vals, 2)), float(np.percentile(vals, 99.5))) if vals.size else (-1.0, 1.0)
    norm = np.clip((similarity - lo) / max(hi - lo, 1e-6), 0, 1)
    rgba = (matplotlib.colormaps["turbo"](norm) * 255).astype(np.uint8)
    rgba[..., 3] = np.where(occ, 255, 0)
    cell = np.zeros((X, Y, Z), dtype=[("similarity", "<f4"), ("density", "<f4"), ("red", "u1"), ("green", "u1"),
                                      ("blue", "u1"), ("alpha", "u1")])
    cell["similarity"] = np.where(occ, similarity, np.nan)
    cell["density"] = density
    for i, c in enumerate(("red", "green", "blue", "alpha")):
        cell[c] = rgba[..., i]
    data = np.ascontiguousarray(cell.transpose(2, 1, 0)).tobytes()  # [z, y, x]
    stride = cell.dtype.itemsize
    vs = grid.voxel_size
    fields = [PackedElementField(name="similarity", offset=0, type=PackedElementField.FLOAT32),
              PackedElementField(name="density", offset=4, type=PackedElementField.FLOAT32)]
    fields += [PackedElementField(name=c, offset=8 + i, type=PackedElementField.UINT8)
               for i, c in enumerate(("red", "green", "blue", "alpha"))]
    return VoxelGrid(
        timestamp=Timestamp(seconds=t_us // 1_000_000, nanos=(t_us % 1_000_000) * 1000),
        frame_id="base_link",
        pose=Pose(position=Vector3(x=grid.bounds[0], y=grid.bounds[1], z=grid.bounds[2]), orientation=Quaternion(w=1.0)),
        row_count=Y,
        column_count=X,
        cell_size=Vector3(x=vs[0], y=vs[1], z=vs[2]),
        slice_stride=X * Y * stride,
        row_stride=X * stride,
        cell_stride=stride,
        fields=fields,
        data=data,
    )


def write_query_mcap(path: Path, keyframe, sims_by_slug: dict, density: np.ndarray, grid: GridConfig, tau: float) -> Path:
    """MCAP with one VoxelGrid per query (``/query/<slug>``), the six camera images + calibration, and /tf."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    from langocc.rendering import camera_to_reference

    t_us = int(keyframe.timestamp_us)
    t_ns = t_us * 1000
    ts = Timestamp(seconds=t_us // 1_000_000, nanos=(t_us % 1_000_000) * 1000)
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f)
            tfs = []
            for cam in keyframe.cameras:
                T = camera_to_reference(keyframe.T_world_ego_lidar, cam.T_world_ego, cam.T_ego_cam)
                w, x, y, z = matrix_to_quat_wxyz(T[:3, :3])
                tfs.append(FrameTransform(timestamp=ts, parent_frame_id="base_link", child_frame_id=cam.name,
                                          translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                          rotation=Quaternion(x=x, y=y, z=z, w=w)))
            writer.write_message("/tf", FrameTransforms(transforms=tfs), log_time=t_ns, publish_time=t_ns)
            for cam in keyframe.cameras:
                H, W = cam.image.shape[:2]
                K = np.asarray(cam.K, dtype=np.float64)
                P = np.concatenate([K, np.zeros((3, 1))], axis=1)
                writer.write_message(f"/{cam.name}/camera_info", CameraCalibration(
                    timestamp=ts, frame_id=cam.name, width=W, height=H, distortion_model="plumb_bob",
                    D=[0.0] * 5, K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist()),
                    log_time=t_ns, publish_time=t_ns)
                writer.write_message(f"/{cam.name}/image", CompressedImage(
                    timestamp=ts, frame_id=cam.name, data=_jpeg_of(cam), format="jpeg"), log_time=t_ns, publish_time=t_ns)
            for slug, sim in sims_by_slug.items():
                writer.write_message(QUERY_TOPIC.format(slug=slug), voxel_grid_message(sim, density, grid, tau, t_us),
                                     log_time=t_ns, publish_time=t_ns)
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _jpeg_of(cam) -> bytes:
    jpeg = getattr(cam, "jpeg", None)
    if isinstance(jpeg, (bytes, bytearray)):
        return bytes(jpeg)
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(cam.image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError(f"could not encode the image of {cam.name} as JPEG")
    return buf.tobytes()
