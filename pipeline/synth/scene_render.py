"""Render one scene: every keyframe's cameras, LiDAR, Occ3D labels and instance files, plus its table records.

Runs in a worker process; writes files under the (temporary) dataroot and returns plain records, so the
tables can be assembled in scene order by :mod:`.writer`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from langocc.geometry import invert_transform, make_transform, matrix_to_quat_wxyz, scale_intrinsics, transform_points

from . import camera_render, lidar, occ3d_labels
from .config import IDS_PER_SCENE, SynthConfig
from .constants import CAMERA_NAMES, CAMERA_OFFSETS_US, FULL_HEIGHT, FULL_WIDTH, LIDAR_NAME, LIDARSEG_CATEGORIES, \
    OCC3D_CLASSES, nuscenes_calibration
from .files import make_token, npy_bytes, npz_bytes, write_bytes
from .layout import build_world
from .meshes import dynamic_soup, static_soup
from .raycast import MeshScene
from .world import ZONE_CLASS, World

KEYFRAME_PERIOD_US = 500_000
BASE_TIMESTAMP_US = 1_533_151_603_547_590
ANNOTATION_RANGE = 55.0
"""Objects within this distance (m, in the ground plane) of the ego get a sample_annotation at a keyframe."""
MIN_DEPTH_MATCH = 1.0
"""POP-3D matching points: a LiDAR point matches a camera if it projects into the image with depth > 1 m."""


@dataclass
class SceneJob:
    config: SynthConfig
    scene_index: int
    split: str
    root: str
    write_preview: bool = False


@dataclass
class SceneResult:
    scene_index: int
    tables: dict[str, list[dict]] = field(default_factory=dict)
    instances: list[dict] = field(default_factory=list)
    retrieval: list[dict] = field(default_factory=list)
    occ3d_info: dict = field(default_factory=dict)
    class_voxel_counts: list[int] = field(default_factory=list)


def scene_names(config: SynthConfig, i: int) -> dict[str, str]:
    """Deterministic names and tokens of scene ``i``."""
    seed = config.seed
    return {"scene_token": make_token("scene", seed, i), "log_token": make_token("log", seed, i),
            "map_token": make_token("map", seed, i), "scene_name": f"synth-{i + 1:04d}",
            "logfile": f"synth-s{seed}-scene{i + 1:04d}"}


def sensor_calibration(config: SynthConfig) -> dict[str, dict]:
    """Per channel: T_ego_sensor (4x4), translation, rotation, K (3x3 at the image size) for cameras."""
    calib = nuscenes_calibration()
    W, H = config.image_size
    out = {}
    for ch in (LIDAR_NAME,) + CAMERA_NAMES:
        c = calib[ch]
        entry = {"translation": list(c["translation"]), "rotation": list(c["rotation"]),
                 "T_ego_sensor": make_transform(c["translation"], c["rotation"])}
        if ch != LIDAR_NAME:
            K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fx"], c["cy"]], [0.0, 0.0, 1.0]])
            entry["K"] = scale_intrinsics(K, W / FULL_WIDTH, H / FULL_HEIGHT)
        out[ch] = entry
    return out


def ego_pose(world: World, t: float) -> np.ndarray:
    """T_world_ego at scene time t (s); the ego frame sits on the road surface, level."""
    x, y, yaw = world.ego.pose(t)
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, 0.0)
    return T


def _pose_record(token: str, ts: int, T: np.ndarray) -> dict:
    return {"token": token, "timestamp": int(ts), "rotation": matrix_to_quat_wxyz(T[:3, :3]),
            "translation": [float(v) for v in T[:3, 3]]}


def _box_visibility(inst_T: np.ndarray, wlh, z_centre: float, cams: list[dict]) -> float:
    """Fraction of 27 points spread through the box that some camera sees: a point counts when the first surface
    along its pixel ray is at most half the box's smaller horizontal extent (+ 0.1 m) in front of it, i.e. on
    the object itself rather than on an occluder."""
    w, l, h = wlh
    g = np.array([-0.35, 0.0, 0.35])
    pts = np.stack(np.meshgrid(g * l, g * w, g * h + z_centre, indexing="ij"), -1).reshape(-1, 3)
    pts_w = transform_points(inst_T, pts)
    seen = np.zeros(len(pts), bool)
    for cam in cams:
        p = transform_points(invert_transform(cam["T_world_cam"]), pts_w)
        z = p[:, 2]
        ok = z > 0.1
        uv = np.full((len(p), 2), -1, np.int64)
        uv[ok] = np.round(p[ok, :2] / z[ok, None] * [cam["K"][0, 0], cam["K"][1, 1]] + cam["K"][:2, 2]).astype(int)
        H, W = cam["distance"].shape
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        idx = np.nonzero(ok)[0]
        d = np.linalg.norm(p[idx], axis=1)
        seen[idx[d <= cam["distance"][uv[idx, 1], uv[idx, 0]] + 0.5 * min(w, l) + 0.1]] = True
    return float(seen.mean())


def _visibility_token(frac: float) -> str:
    return "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"


OCC3D_PALETTE = np.array([
    [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255], [200, 180, 0],
    [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75],
    [150, 240, 80], [230, 230, 250], [0, 175, 0], [255, 255, 255]], np.uint8)
"""RGB colour of each Occ3D label (17 = free: white) for previews."""


def bev_image(semantics: np.ndarray) -> np.ndarray:
    """Top view (X rows flipped so +x is up, Y columns flipped so +y is left) of the highest occupied label."""
    occ = semantics != 17
    Z = semantics.shape[2]
    top = np.where(occ.any(axis=2), Z - 1 - np.argmax(occ[:, :, ::-1], axis=2), 0)
    lab = np.take_along_axis(semantics, top[:, :, None], axis=2)[:, :, 0]
    return OCC3D_PALETTE[lab][::-1, ::-1]


def render_scene(job: SceneJob, progress=None) -> SceneResult:
    """Render scene ``job.scene_index`` into ``job.root``; return its records. ``progress()`` is called per frame."""
    scene = _SceneRender(job)
    for k in range(job.config.frames):
        scene.render_frame(k)
        if progress is not None:
            progress()
    return scene.finish()


class _SceneRender:
    """One scene's world, sensors and records while its keyframes are rendered (the steps of :func:`render_scene`).

    Randomness: the world from ``(seed, scene)``, the sensor time jitter from ``(seed, scene, 11)`` (scene start,
    then per keyframe its LiDAR time and the six camera times), camera noise per (keyframe, camera).
    """

    def __init__(self, job: SceneJob):
        cfg, i = job.config, job.scene_index
        self.job, self.cfg, self.i = job, cfg, i
        self.root = Path(job.root)
        world = self.world = build_world(cfg.seed, i, cfg.frames)
        n_local = len(world.instances)
        if n_local >= IDS_PER_SCENE:
            raise ValueError(f"scene {i} has {n_local} objects; at most {IDS_PER_SCENE - 1} fit its id range "
                             f"(use fewer --frames)")
        self.id_offset = id_offset = i * IDS_PER_SCENE
        self.names = scene_names(cfg, i)
        self.seed = seed = cfg.seed
        self.W, self.H = cfg.image_size
        self.calib = calib = sensor_calibration(cfg)
        self.cs_tokens = {ch: make_token("calibrated_sensor", seed, i, ch) for ch in calib}
        self.mat_rgb, self.mat_pattern, self.mat_refl = world.materials.arrays()
        self.static = MeshScene(static_soup(world, id_offset))
        self.rng_t = np.random.default_rng([seed, i, 11])
        self.start_us = (BASE_TIMESTAMP_US + seed * 7_919_000_000 + i * 60_000_000
                         + int(self.rng_t.integers(0, 1_000_000)))
        self.centres = occ3d_labels.voxel_centres()
        self.centres_flat = self.centres.reshape(-1, 3)
        self.lidar_lookup = occ3d_labels.lidar_beam_lookup(self.centres_flat, calib[LIDAR_NAME]["T_ego_sensor"])
        self.cam_candidates = [
            occ3d_labels.camera_candidates(self.centres_flat, calib[ch]["T_ego_sensor"], calib[ch]["K"], self.W, self.H)
            for ch in CAMERA_NAMES]
        self.res = SceneResult(i)
        self.t = {k: [] for k in ("sample", "sample_data", "ego_pose", "sample_annotation", "lidarseg")}
        self.sample_tokens = [make_token("sample", seed, i, k) for k in range(cfg.frames)]
        self.sd_tokens = {ch: [make_token("sample_data", seed, i, k, ch) for k in range(cfg.frames)] for ch in calib}
        self.inst_by_local = {inst.local_id: inst for inst in world.instances}
        self.ann_per_instance: dict[int, list[str]] = {}
        self.retrieval_frames = [k for k in range(cfg.frames) if k % 2 == 1 or cfg.frames == 1]
        self.class_counts = np.zeros(18, np.int64)
        self.occ_infos = {}
        self.seg_lut = np.zeros(id_offset + IDS_PER_SCENE, np.uint8)
        for inst in world.instances:
            self.seg_lut[id_offset + inst.local_id] = inst.lidarseg_index
        self._dynamic: dict[float, MeshScene] = {}

    def _scenes_at(self, tt: float) -> list[MeshScene]:
        """The static mesh and the moving objects' mesh at scene time ``tt`` (built once per time and keyframe)."""
        if tt not in self._dynamic:
            self._dynamic[tt] = MeshScene(dynamic_soup(self.world, tt, self.id_offset))
        return [self.static, self._dynamic[tt]]

    def render_frame(self, k: int) -> None:
        """Keyframe ``k``: LiDAR, cameras, Occ3D labels, its table records, annotations, retrieval sample."""
        t0_us = self.start_us + k * KEYFRAME_PERIOD_US + (int(self.rng_t.integers(-3000, 3001)) if k else 0)
        t0 = (t0_us - self.start_us) / 1e6
        T_world_ego0 = ego_pose(self.world, t0)
        self._dynamic = {}
        sweep, T_world_lidar, lidar_file = self._lidar(k, t0_us, t0, T_world_ego0)
        sensor_times = {LIDAR_NAME: (t0_us, T_world_ego0, lidar_file, "pcd", 0, 0)}
        cams = self._cameras(k, t0_us, sensor_times)
        gt_rel = self._occ3d(k, t0, T_world_ego0, cams, sweep)
        self._sample_records(k, t0_us, sensor_times)
        self._annotations(k, t0, T_world_ego0, sweep, cams)
        if k in self.retrieval_frames:
            row = _retrieval_sample(self.cfg, self.i, k, self.sample_tokens[k], self.job.split, sweep, T_world_lidar,
                                    cams, self.inst_by_local, self.id_offset, self.root)
            if row is not None:
                self.res.retrieval.append(row)
        tokens = self.sample_tokens
        self.occ_infos[tokens[k]] = {
            "timestamp": int(t0_us), "gt_path": gt_rel,
            "prev": tokens[k - 1] if k else "", "next": tokens[k + 1] if k + 1 < self.cfg.frames else "",
            "ego_pose": {"translation": [float(v) for v in T_world_ego0[:3, 3]],
                         "rotation": matrix_to_quat_wxyz(T_world_ego0[:3, :3])}}

    def _lidar(self, k: int, t0_us: int, t0: float, T_world_ego0: np.ndarray):
        """Cast the keyframe sweep; write the .pcd.bin, its instance ids and its lidarseg file."""
        root, cfg = self.root, self.cfg
        T_world_lidar = T_world_ego0 @ self.calib[LIDAR_NAME]["T_ego_sensor"]
        sweep = lidar.scan(self._scenes_at(t0), T_world_lidar, self.mat_refl)
        lidar_basename = f"{self.names['logfile']}__{LIDAR_NAME}__{t0_us}"
        lidar_file = f"samples/{LIDAR_NAME}/{lidar_basename}.pcd.bin"
        write_bytes(root / lidar_file, sweep.points.tobytes())
        write_bytes(root / f"synthetic/instances/{LIDAR_NAME}/{lidar_basename}.bin", sweep.instance.tobytes())
        lidarseg = self.seg_lut[sweep.instance]
        lidar_sd = self.sd_tokens[LIDAR_NAME][k]
        seg_file = f"lidarseg/{cfg.version}/{lidar_sd}_lidarseg.bin"
        write_bytes(root / seg_file, lidarseg.tobytes())
        self.t["lidarseg"].append({"token": lidar_sd, "sample_data_token": lidar_sd, "filename": seg_file})
        return sweep, T_world_lidar, lidar_file

    def _cameras(self, k: int, t0_us: int, sensor_times: dict) -> list[dict]:
        """Render the six cameras at their own times; write the JPEGs and instance PNGs."""
        world, root, seed, i, W, H = self.world, self.root, self.seed, self.i, self.W, self.H
        cams = []
        for c_idx, ch in enumerate(CAMERA_NAMES):
            tc_us = t0_us + CAMERA_OFFSETS_US[ch] + int(self.rng_t.integers(-1500, 1501))
            tc = (tc_us - self.start_us) / 1e6
            T_world_ego_c = ego_pose(world, tc)
            T_world_cam = T_world_ego_c @ self.calib[ch]["T_ego_sensor"]
            K = self.calib[ch]["K"]
            img = camera_render.render_camera(self._scenes_at(tc), K, W, H, T_world_cam, self.mat_rgb, self.mat_pattern,
                                              world.sun_direction, np.random.default_rng([seed, i, k, c_idx, 3]))
            base = f"{self.names['logfile']}__{ch}__{tc_us}"
            cam_file = f"samples/{ch}/{base}.jpg"
            ok, jpg = cv2.imencode(".jpg", img.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            assert ok
            write_bytes(root / cam_file, jpg.tobytes())
            ok, png = cv2.imencode(".png", img.instance)
            assert ok
            write_bytes(root / f"synthetic/instances/{ch}/{base}.png", png.tobytes())
            sensor_times[ch] = (tc_us, T_world_ego_c, cam_file, "jpg", W, H)
            cams.append({"name": ch, "T_world_cam": T_world_cam, "T_world_ego": T_world_ego_c, "K": K,
                         "distance": img.distance, "rgb": img.rgb})
        return cams

    def _occ3d(self, k: int, t0: float, T_world_ego0: np.ndarray, cams: list[dict], sweep) -> str:
        """Voxelise the keyframe with its camera and LiDAR visibility masks; write labels.npz (and the preview of
        keyframe 0); returns the labels' path under the dataroot."""
        sem, vox_inst = occ3d_labels.voxelize(self.world, T_world_ego0, t0, self.id_offset, self.centres)
        T_ego0_world = invert_transform(T_world_ego0)
        T_ego0_cams = [T_ego0_world @ c["T_world_cam"] for c in cams]
        mask_cam = occ3d_labels.camera_visibility_mask(self.centres_flat, T_ego0_cams, [c["K"] for c in cams],
                                                       [c["distance"] for c in cams], candidates=self.cam_candidates)
        mask_lid = occ3d_labels.lidar_visibility_mask(self.centres_flat, self.calib[LIDAR_NAME]["T_ego_sensor"],
                                                      sweep.range_image, lookup=self.lidar_lookup)
        shape = occ3d_labels.GRID_SHAPE
        gt_rel = f"gts/{self.names['scene_name']}/{self.sample_tokens[k]}/labels.npz"
        write_bytes(self.root / gt_rel, npz_bytes(semantics=sem, mask_lidar=mask_lid.reshape(shape).astype(np.uint8),
                                                  mask_camera=mask_cam.reshape(shape).astype(np.uint8)))
        self.class_counts += np.bincount(sem.ravel(), minlength=18)
        if self.job.write_preview and k == 0:
            _write_preview(self.root / "synthetic/preview.png", cams, sem, mask_cam.reshape(shape))
        return gt_rel

    def _sample_records(self, k: int, t0_us: int, sensor_times: dict) -> None:
        """The keyframe's sample row and each sensor's sample_data and ego_pose rows."""
        tokens, sd_tokens, n = self.sample_tokens, self.sd_tokens, self.cfg.frames
        self.t["sample"].append({"token": tokens[k], "timestamp": int(t0_us),
                                 "prev": tokens[k - 1] if k else "",
                                 "next": tokens[k + 1] if k + 1 < n else "",
                                 "scene_token": self.names["scene_token"]})
        for ch, (ts, T_we, fname, fmt, w_, h_) in sensor_times.items():
            tok = sd_tokens[ch][k]
            self.t["ego_pose"].append(_pose_record(tok, ts, T_we))
            self.t["sample_data"].append({
                "token": tok, "sample_token": tokens[k], "ego_pose_token": tok,
                "calibrated_sensor_token": self.cs_tokens[ch], "timestamp": int(ts), "fileformat": fmt,
                "is_key_frame": True, "height": h_, "width": w_, "filename": fname,
                "prev": sd_tokens[ch][k - 1] if k else "",
                "next": sd_tokens[ch][k + 1] if k + 1 < n else ""})

    def _annotations(self, k: int, t0: float, T_world_ego0: np.ndarray, sweep, cams: list[dict]) -> None:
        """sample_annotation rows of the annotated objects within :data:`ANNOTATION_RANGE` of the ego."""
        seed, i, id_offset = self.seed, self.i, self.id_offset
        n_pts = np.bincount(sweep.instance, minlength=id_offset + IDS_PER_SCENE)
        for inst in self.world.objects():
            if not inst.annotated:
                continue
            T_wo = inst.T_world_obj(t0)
            if np.hypot(*(T_wo[:2, 3] - T_world_ego0[:2, 3])) > ANNOTATION_RANGE:
                continue
            w_, l_, h_ = inst.model.wlh
            tok = make_token("sample_annotation", seed, i, inst.local_id, k)
            centre = transform_points(T_wo, np.array([[0.0, 0.0, h_ / 2]]))[0]
            vis = _box_visibility(T_wo, inst.model.wlh, h_ / 2, cams)
            self.t["sample_annotation"].append({
                "token": tok, "sample_token": self.sample_tokens[k],
                "instance_token": make_token("instance", seed, i, inst.local_id),
                "visibility_token": _visibility_token(vis),
                "attribute_tokens": [make_token("attribute", inst.attribute)] if inst.attribute else [],
                "translation": [float(v) for v in centre], "size": [float(w_), float(l_), float(h_)],
                "rotation": matrix_to_quat_wxyz(T_wo[:3, :3]), "prev": "", "next": "",
                "num_lidar_pts": int(n_pts[id_offset + inst.local_id]), "num_radar_pts": 0})
            self.ann_per_instance.setdefault(inst.local_id, []).append(tok)

    def finish(self) -> SceneResult:
        """Link the annotation chains; the scene's tables, map image and instance table rows."""
        res = self.res
        res.tables = self._tables()
        ok, png = cv2.imencode(".png", ZONE_CLASS_PALETTE_BGR[self.world.ground.zone[::-1]])
        write_bytes(self.root / f"maps/{self.names['map_token']}.png", png.tobytes())
        res.instances = self._instance_rows()
        res.occ3d_info = self.occ_infos
        res.class_voxel_counts = self.class_counts.tolist()
        return res

    def _tables(self) -> dict[str, list[dict]]:
        cfg, seed, i, names, calib, cs_tokens = self.cfg, self.seed, self.i, self.names, self.calib, self.cs_tokens
        by_token = {a["token"]: a for a in self.t["sample_annotation"]}
        instance_records = []
        for local_id, toks in self.ann_per_instance.items():
            for a, b in zip(toks[:-1], toks[1:]):
                by_token[a]["next"], by_token[b]["prev"] = b, a
            inst = self.inst_by_local[local_id]
            instance_records.append({"token": make_token("instance", seed, i, local_id),
                                     "category_token": make_token("category", LIDARSEG_CATEGORIES[inst.lidarseg_index]),
                                     "nbr_annotations": len(toks), "first_annotation_token": toks[0],
                                     "last_annotation_token": toks[-1]})
        return {
            "scene": [{"token": names["scene_token"], "log_token": names["log_token"], "nbr_samples": cfg.frames,
                       "first_sample_token": self.sample_tokens[0], "last_sample_token": self.sample_tokens[-1],
                       "name": names["scene_name"], "description": self.world.description}],
            "log": [{"token": names["log_token"], "logfile": names["logfile"], "vehicle": "synth-ego",
                     "date_captured": "2018-08-01", "location": "synthetic-town"}],
            "map": [{"token": names["map_token"], "log_tokens": [names["log_token"]], "category": "semantic_prior",
                     "filename": f"maps/{names['map_token']}.png"}],
            "calibrated_sensor": [{"token": cs_tokens[ch], "sensor_token": make_token("sensor", ch),
                                   "translation": calib[ch]["translation"], "rotation": calib[ch]["rotation"],
                                   "camera_intrinsic": calib[ch]["K"].tolist() if "K" in calib[ch] else []}
                                  for ch in (LIDAR_NAME,) + CAMERA_NAMES],
            "instance": instance_records, **self.t}

    def _instance_rows(self) -> list[dict]:
        """Rows of synthetic/instances.json for this scene (global ids: ``scene * IDS_PER_SCENE + local id``)."""
        names, seed, i = self.names, self.seed, self.i
        return [{
            "id": self.id_offset + inst.local_id,
            "scene_name": names["scene_name"], "scene_token": names["scene_token"],
            "kind": inst.kind, "description": inst.description, "colour": inst.colour, "occ3d_class": inst.occ3d_class,
            "occ3d_name": OCC3D_CLASSES[inst.occ3d_class], "lidarseg_index": inst.lidarseg_index,
            "lidarseg_name": LIDARSEG_CATEGORIES[inst.lidarseg_index],
            "instance_token": make_token("instance", seed, i, inst.local_id) if inst.local_id in self.ann_per_instance
            else None,
            "moving": bool(inst.moving)} for inst in self.world.instances]


ZONE_CLASS_PALETTE_BGR = OCC3D_PALETTE[ZONE_CLASS][:, ::-1].copy()


def matching_points(points_lidar: np.ndarray, T_world_lidar: np.ndarray, cams: list[dict]) -> np.ndarray:
    """Sorted indices (int64) of LiDAR points that project into some camera with depth > 1 m (POP-3D's rule)."""
    pw = transform_points(T_world_lidar, points_lidar[:, :3].astype(np.float64))
    hit = np.zeros(len(pw), bool)
    for cam in cams:
        p = transform_points(invert_transform(cam["T_world_cam"]), pw)
        z = p[:, 2]
        ok = z > MIN_DEPTH_MATCH
        uv = p[ok, :2] / z[ok, None] * [cam["K"][0, 0], cam["K"][1, 1]] + cam["K"][:2, 2]
        H, W = cam["distance"].shape
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
        hit[np.nonzero(ok)[0][inside]] = True
    return np.nonzero(hit)[0].astype(np.int64)


def _retrieval_sample(cfg, i, k, sample_token, split, sweep, T_world_lidar, cams, inst_by_local, id_offset, root):
    """One POP-3D benchmark sample: a query = the description of a visible object, positives = its points."""
    rng = np.random.default_rng([cfg.seed, i, k, 5])
    match = matching_points(sweep.points, T_world_lidar, cams)
    local = sweep.instance.astype(np.int64) - id_offset
    counts = np.bincount(local[match], minlength=IDS_PER_SCENE)
    objects = [lid for lid in np.nonzero(counts >= 30)[0] if lid in inst_by_local
               and inst_by_local[lid].model is not None]
    ground = [lid for lid in np.nonzero(counts >= 30)[0] if lid in inst_by_local and inst_by_local[lid].model is None]
    pool = objects if objects and (rng.random() < 0.85 or not ground) else ground
    if not pool:
        return None
    query = inst_by_local[int(pool[int(rng.integers(len(pool)))])].description
    desc = np.array([inst_by_local[lid].description if lid in inst_by_local else "" for lid in range(IDS_PER_SCENE)],
                    dtype=object)
    labels = (desc[np.clip(local, 0, IDS_PER_SCENE - 1)] == query).astype(np.uint8)
    ann_path = f"annotations/{sample_token}__retrieval.npy"
    pts_path = f"matching_points/{sample_token}__points.npy"
    write_bytes(root / "retrieval" / ann_path, npy_bytes(labels))
    write_bytes(root / "retrieval" / pts_path, npy_bytes(match))
    return {"token": sample_token, "scene_split": split, "ann_path": ann_path, "pts_path": pts_path, "query": query}


def _write_preview(path: Path, cams: list[dict], sem: np.ndarray, mask_cam: np.ndarray) -> None:
    """6 cameras (front row: FRONT_LEFT, FRONT, FRONT_RIGHT; back row: BACK_LEFT, BACK, BACK_RIGHT) + GT BEV."""
    by = {c["name"]: c["rgb"] for c in cams}
    rows = [np.concatenate([by["CAM_FRONT_LEFT"], by["CAM_FRONT"], by["CAM_FRONT_RIGHT"]], axis=1),
            np.concatenate([by["CAM_BACK_LEFT"], by["CAM_BACK"], by["CAM_BACK_RIGHT"]], axis=1)]
    grid = np.concatenate(rows, axis=0)
    sem_vis = np.where(mask_cam.astype(bool), sem, 17).astype(np.uint8)
    bev = np.concatenate([bev_image(sem), bev_image(sem_vis)], axis=1)
    scale = grid.shape[0] / bev.shape[0]
    bev = cv2.resize(bev, (int(bev.shape[1] * scale), grid.shape[0]), interpolation=cv2.INTER_NEAREST)
    out = np.concatenate([grid, bev], axis=1)
    ok, png = cv2.imencode(".png", out[:, :, ::-1])
    write_bytes(path, png.tobytes())
