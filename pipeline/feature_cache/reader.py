"""Reading the feature cache (the API of docs/design.md, "Feature cache reader API")."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator, Optional, Sequence, Union

import cv2
import numpy as np
import pyarrow as pa

from langocc.errors import DataError, SchemaMismatchError
from langocc.pipeline.feature_cache.encoding import dequantize_int8, sample_int8_map
from langocc.pipeline.feature_cache.schema import (
    MANIFEST, SCHEMA_NAME, SCHEMA_VERSION, check_shard_schema,
)
from langocc.pipeline.feature_cache.io import check_file, checksum_ok, read_json
from langocc.pipeline.feature_cache.writer import FLOAT_COLUMNS


@dataclass(frozen=True)
class CacheMeta:
    """What a cache holds: teacher, feature size, reducer, image size."""

    teacher_id: str
    teacher_version: str
    feature_dim: int  # L, or L' for a reduced cache
    reducer_id: Optional[str]
    image_size: tuple[int, int]  # (H, W) of the cached images
    schema_version: int
    n_rows: int
    teacher_dim: int = 0  # L of the teacher (= feature_dim unless reduced)
    teacher_config: dict = field(default_factory=dict)  # options that rebuild the teacher (build_teacher(**...))
    feature_encoding: str = "int8_map"
    vocabulary_hash: str = ""


@dataclass(frozen=True)
class TextEmbeddings:
    """Embeddings of the vocabulary prompts in the cache's feature space."""

    prompts: list[str]
    class_names: list[str]  # vocabulary class of each prompt (incl. "background")
    embeddings: np.ndarray  # (P, L) float32, L2-normalised
    occ3d_indices: list[int] = field(default_factory=list)  # Occ3D label of each prompt's class


@dataclass(frozen=True)
class SceneEntry:
    scene_name: str
    scene_token: str
    split: str
    n_keyframes: int
    shard: str = ""  # file name relative to the cache dir


@dataclass(frozen=True)
class GTRef:
    """Where the ground truth of a keyframe lives: MCAP file name (in the MCAP dir) and sample token."""

    mcap_file: str
    sample_token: str


class CachedCamera:
    """One cached camera image of a keyframe. Arrays are decoded on access (``image`` once, then kept)."""

    __slots__ = ("name", "cam_index", "sample_data_token", "timestamp_us", "K", "T_world_ego", "T_ego_cam",
                 "ray_uv", "ray_depth", "ray_point_index", "image_size", "orig_size", "map_size",
                 "_jpeg", "_codes", "_scales", "__dict__")

    def __init__(self, *, name, cam_index, sample_data_token, timestamp_us, K, T_world_ego, T_ego_cam, ray_uv,
                 ray_depth, ray_point_index, image_size, orig_size, map_size, jpeg, codes, scales):
        self.name: str = name
        self.cam_index: int = cam_index
        self.sample_data_token: str = sample_data_token
        self.timestamp_us: int = timestamp_us
        self.K: np.ndarray = K  # (3, 3) at image_size
        self.T_world_ego: np.ndarray = T_world_ego  # (4, 4) ego pose at the camera timestamp
        self.T_ego_cam: np.ndarray = T_ego_cam  # (4, 4)
        self.ray_uv: np.ndarray = ray_uv  # (M, 2) float32 pixel coords in the cache image
        self.ray_depth: np.ndarray = ray_depth  # (M,) float32 camera z-depth (m)
        self.ray_point_index: np.ndarray = ray_point_index  # (M,) int32 LiDAR point index
        self.image_size: tuple[int, int] = image_size  # (H, W)
        self.orig_size: tuple[int, int] = orig_size  # (H, W) of the original image
        self.map_size: tuple[int, int] = map_size  # (h, w) of the stored teacher map
        self._jpeg, self._codes, self._scales = jpeg, codes, scales

    @cached_property
    def image(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB at the cache image size."""
        bgr = cv2.imdecode(np.frombuffer(self._jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"camera {self.sample_data_token}: cached JPEG does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    @property
    def jpeg(self) -> bytes:
        """The cached JPEG bytes."""
        return self._jpeg

    @property
    def feature_dim(self) -> int:
        return self._codes.shape[-1]

    def feature_map(self) -> np.ndarray:
        """(h, w, L) float32 stored teacher map (dequantised, cells as stored)."""
        return dequantize_int8(self._codes, self._scales)

    def features_at(self, uv: np.ndarray) -> np.ndarray:
        """(K, L) float32 L2-normalised features at pixels uv (K, 2) of the cache image (bilinear on the map)."""
        return sample_int8_map(self._codes, self._scales, uv, self.image_size)

    @property
    def ray_features(self) -> np.ndarray:
        """(M, L) float32 teacher features at ray_uv (computed on each access)."""
        return self.features_at(self.ray_uv)


@dataclass
class CachedKeyframe:
    sample_token: str
    index: int
    timestamp_us: int
    T_world_ego_lidar: np.ndarray  # (4, 4) ego pose at the keyframe LiDAR time (reference frame ego(t0))
    cameras: list[CachedCamera]  # CAMERA_NAMES order
    gt_ref: GTRef


@dataclass
class CachedScene:
    scene_name: str
    scene_token: str
    split: str
    keyframes: list[CachedKeyframe]  # time-ordered


def _lists(col: pa.Array, dtype, width: int = 1) -> list[np.ndarray]:
    """Split a list<...> column into per-row numpy arrays (reshaped to (-1, width) if width > 1)."""
    offsets = col.offsets.to_numpy()
    values = col.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    out = [values[offsets[i]:offsets[i + 1]] for i in range(len(col))]
    return [o.reshape(-1, width) for o in out] if width > 1 else out


def _fixed(col: pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape((len(col),) + shape)


def _check_finite(source: str, py: dict, name: str, rows) -> None:
    """DataError naming the shard, sample and camera of the first row of ``rows`` (arrays) holding a NaN / inf."""
    for r, a in enumerate(rows):
        if not np.isfinite(a).all():
            raise DataError(f"{source}: sample {py['sample_token'][r]} {py['camera'][r]}: non-finite {name} in the "
                            "cache; re-extract it")


def keyframes_from_table(table: pa.Table, feature_dim: int, source: str = "shard") -> list[CachedKeyframe]:
    """Group the rows of a shard table (ordered) into keyframes of decoded cameras. A non-finite float (ray,
    pose, intrinsics, scale) or a feature map of the wrong size is a DataError naming ``source`` and the camera."""
    t = table.combine_chunks()
    c = {name: t.column(name).chunk(0) if t.column(name).num_chunks else t.column(name) for name in t.column_names}
    n = t.num_rows
    py = {k: c[k].to_pylist() for k in ("sample_token", "camera", "sample_data_token", "gt_mcap", "gt_sample_token",
                                        "image_jpeg", "feat_codes")}
    ints = {k: c[k].to_numpy() for k in ("keyframe_index", "keyframe_timestamp_us", "cam_index", "cam_timestamp_us",
                                         "image_height", "image_width", "orig_height", "orig_width", "feat_h",
                                         "feat_w")}
    K = _fixed(c["K"], (3, 3))
    T_we, T_ec, T_wl = (_fixed(c[k], (4, 4)) for k in ("T_world_ego", "T_ego_cam", "T_world_ego_lidar"))
    uv = _lists(c["ray_uv"], np.float32, 2)
    depth = _lists(c["ray_depth"], np.float32)
    pidx = _lists(c["ray_point_index"], np.int32)
    scales = _lists(c["feat_scales"], np.float32)
    arrays = {"K": K, "T_world_ego": T_we, "T_ego_cam": T_ec, "T_world_ego_lidar": T_wl, "ray_uv": uv,
              "ray_depth": depth, "feat_scales": scales}
    assert set(arrays) == set(FLOAT_COLUMNS)
    for name, rows in arrays.items():
        flat = c[name].flatten() if pa.types.is_fixed_size_list(c[name].type) else c[name].values
        if flat.null_count or not np.isfinite(flat.to_numpy(zero_copy_only=False)).all():
            _check_finite(source, py, name, rows)
    keyframes: list[CachedKeyframe] = []
    for r in range(n):
        h, w = int(ints["feat_h"][r]), int(ints["feat_w"][r])
        codes = np.frombuffer(py["feat_codes"][r], np.int8)
        if codes.size != h * w * feature_dim:
            raise DataError(f"{source}: camera {py['sample_data_token'][r]}: feature codes of {codes.size} bytes, "
                            f"expected {h}x{w}x{feature_dim}")
        if scales[r].size != h * w:
            raise DataError(f"{source}: camera {py['sample_data_token'][r]}: {scales[r].size} feature scales, "
                            f"expected {h}x{w}")
        cam = CachedCamera(
            name=py["camera"][r], cam_index=int(ints["cam_index"][r]), sample_data_token=py["sample_data_token"][r],
            timestamp_us=int(ints["cam_timestamp_us"][r]), K=K[r], T_world_ego=T_we[r], T_ego_cam=T_ec[r],
            ray_uv=uv[r], ray_depth=depth[r], ray_point_index=pidx[r],
            image_size=(int(ints["image_height"][r]), int(ints["image_width"][r])),
            orig_size=(int(ints["orig_height"][r]), int(ints["orig_width"][r])), map_size=(h, w),
            jpeg=py["image_jpeg"][r], codes=codes.reshape(h, w, feature_dim), scales=scales[r].reshape(h, w))
        token = py["sample_token"][r]
        if not keyframes or keyframes[-1].sample_token != token:
            keyframes.append(CachedKeyframe(
                sample_token=token, index=int(ints["keyframe_index"][r]),
                timestamp_us=int(ints["keyframe_timestamp_us"][r]), T_world_ego_lidar=T_wl[r], cameras=[],
                gt_ref=GTRef(py["gt_mcap"][r], py["gt_sample_token"][r])))
        keyframes[-1].cameras.append(cam)
    return keyframes


def read_shard(path: Path, record: Optional[dict] = None) -> tuple[pa.Table, dict[str, str]]:
    """(table, langocc metadata) of one shard; SchemaMismatchError / DataError on a foreign or broken file. With
    ``record`` (the shard's manifest entry) its bytes are checked first (:func:`~.io.check_file`)."""
    if record is not None:
        check_file(path, record)
    try:
        with pa.memory_map(str(path)) as source:
            reader = pa.ipc.open_file(source)
            meta = check_shard_schema(reader.schema, path)
            table = reader.read_all()
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"{path}: unreadable Arrow shard ({exc})") from exc
    return table, meta


class FeatureCache:
    """A complete feature cache directory (manifest.json + shards/ + text_embeddings.arrow).

    ``FeatureCache(cache_dir)`` validates the manifest (its own checksum) and schema version. Every file is
    checked against the manifest's checksum (xxh3_128, one pass over its bytes, ~0.1-0.2 ms per MB) before any of
    it is parsed, when this reader first opens it and whenever its stat (inode, size, mtime, ctime) differs from
    the checked one: a changed or corrupt file is a DataError naming it. ``verify=True`` checks every file at
    once; ``checksums=False`` skips the checks (benchmarks only).
    """

    def __init__(self, cache_dir: Union[str, Path], verify: bool = False, checksums: bool = True):
        self.cache_dir = Path(cache_dir)
        self.checksums = checksums
        self._checked: dict[str, tuple] = {}  # file -> stat of the file state that matched the manifest
        path = self.cache_dir / MANIFEST
        if not path.is_file():
            raise DataError(f"{path}: missing; the cache is incomplete (rerun `langocc extract-features` to finish)")
        m = read_json(path, "manifest")
        if checksums and not checksum_ok(m):
            raise DataError(f"{path}: checksum differs from its content (file corrupt or edited); re-extract the "
                            "cache or rerun `langocc extract-features` to rewrite it")
        if m.get("schema") != SCHEMA_NAME:
            raise SchemaMismatchError(f"{path}: not a feature-cache manifest (schema {m.get('schema')!r})")
        if m.get("schema_version") != SCHEMA_VERSION:
            raise SchemaMismatchError(f"{path}: feature-cache schema version {m.get('schema_version')}, this reader "
                                      f"reads version {SCHEMA_VERSION}; re-extract the cache")
        self.manifest = m
        try:
            t = m["teacher"]
            self.meta = CacheMeta(
                teacher_id=t["id"], teacher_version=t["version"], feature_dim=int(m["feature_dim"]),
                reducer_id=m.get("reducer_id") or None, image_size=tuple(m["image_size"]),
                schema_version=int(m["schema_version"]), n_rows=int(m["n_rows"]), teacher_dim=int(t["feature_dim"]),
                teacher_config=dict(t["config"]), feature_encoding=m["feature_encoding"],
                vocabulary_hash=m.get("vocabulary_hash", ""))
            self._records = {s["file"]: s for s in m["shards"]}  # file -> its manifest entry (checksums)
            self._records[m["text_embeddings"]["file"]] = m["text_embeddings"]
            self.scenes()  # every shard entry has the fields of a SceneEntry
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path}: malformed manifest ({type(exc).__name__}: {exc})") from None
        for s in m["shards"]:
            if not (self.cache_dir / s["file"]).is_file():
                raise DataError(f"{self.cache_dir / s['file']}: shard listed in the manifest is missing")
        if verify:
            self.verify()

    def verify(self) -> None:
        """Check every shard and the text table against the manifest's checksums (DataError naming the file)."""
        for rec in [*self.manifest["shards"], self.manifest["text_embeddings"]]:
            check_file(self.cache_dir / rec["file"], rec)

    def check_shard(self, scene: Union[str, SceneEntry]) -> Path:
        """Path of a scene's shard, after checking its bytes against the manifest (unless ``checksums=False``)."""
        entry = scene if isinstance(scene, SceneEntry) else self._entry(scene)
        path = self.cache_dir / entry.shard
        if self.checksums:
            self._check(path, entry.shard, self._records[entry.shard])
        return path

    def _check(self, path: Path, rel: str, record: dict) -> None:
        """check_file once per file state (its stat) for this reader."""
        try:
            st = path.stat()
        except OSError as exc:
            raise DataError(f"{path}: unreadable ({exc.strerror or exc})") from None
        # stat before the bytes are hashed: a change made while they are read shows at the next open
        state = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
        if self._checked.get(rel) != state:
            check_file(path, record)
            self._checked[rel] = state

    # -- listing --------------------------------------------------------------------------------------------------
    def scenes(self) -> list[SceneEntry]:
        return [SceneEntry(s["scene_name"], s["scene_token"], s["split"], int(s["n_keyframes"]), s["file"])
                for s in self.manifest["shards"]]

    def text_embeddings(self) -> TextEmbeddings:
        rel = self.manifest["text_embeddings"]["file"]
        path = self.cache_dir / rel
        if self.checksums:
            self._check(path, rel, self._records[rel])
        try:
            with pa.memory_map(str(path)) as src:
                table = pa.ipc.open_file(src).read_all()
        except (pa.ArrowInvalid, OSError) as exc:
            raise DataError(f"{path}: unreadable text-embedding table ({exc})") from exc
        meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        if meta.get("langocc.teacher_id") != self.meta.teacher_id or \
                int(meta.get("langocc.feature_dim", -1)) != self.meta.feature_dim:
            raise DataError(f"{path}: text embeddings of {meta.get('langocc.teacher_id')} / L="
                            f"{meta.get('langocc.feature_dim')} do not match the cache ({self.meta.teacher_id}, "
                            f"L={self.meta.feature_dim})")
        emb = table.column("embedding").combine_chunks().flatten().to_numpy().astype(np.float32)
        return TextEmbeddings(
            prompts=table.column("prompt").to_pylist(), class_names=table.column("class_name").to_pylist(),
            embeddings=emb.reshape(table.num_rows, self.meta.feature_dim),
            occ3d_indices=[int(v) for v in table.column("occ3d_index").to_pylist()])

    # -- scenes ---------------------------------------------------------------------------------------------------
    def load_scene(self, scene: Union[str, SceneEntry]) -> CachedScene:
        """One scene, all keyframes and cameras (arrays decoded lazily per camera)."""
        entry = scene if isinstance(scene, SceneEntry) else self._entry(scene)
        path = self.check_shard(entry)
        table, meta = read_shard(path)
        if meta["langocc.teacher_id"] != self.meta.teacher_id or int(meta["langocc.feature_dim"]) != \
                self.meta.feature_dim or (meta["langocc.reducer_id"] or None) != self.meta.reducer_id:
            raise DataError(f"{path}: shard of teacher {meta['langocc.teacher_id']} L={meta['langocc.feature_dim']} "
                            f"does not match the manifest ({self.meta.teacher_id}, L={self.meta.feature_dim})")
        keyframes = keyframes_from_table(table, self.meta.feature_dim, str(path))
        if len(keyframes) != entry.n_keyframes:
            raise DataError(f"{path}: {len(keyframes)} keyframes, manifest says {entry.n_keyframes}")
        return CachedScene(entry.scene_name, entry.scene_token, entry.split, keyframes)

    def iter_scenes(self, split: Optional[Union[str, Sequence[str]]] = None) -> Iterator[CachedScene]:
        """Scenes in cache order, optionally only those of a split (or a list of splits)."""
        splits = None if split is None else ({split} if isinstance(split, str) else set(split))
        for entry in self.scenes():
            if splits is None or entry.split in splits:
                yield self.load_scene(entry)

    def _entry(self, scene_name: str) -> SceneEntry:
        for e in self.scenes():
            if e.scene_name == scene_name:
                return e
        raise KeyError(f"scene {scene_name!r} is not in the cache {self.cache_dir}")

    def __repr__(self) -> str:
        m = self.meta
        return (f"FeatureCache({str(self.cache_dir)!r}, teacher={m.teacher_id}, L={m.feature_dim}, "
                f"scenes={len(self.manifest['shards'])}, rows={m.n_rows})")
