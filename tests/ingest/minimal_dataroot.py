"""A hand-built, structurally complete nuScenes dataroot for ingest tests (not a consistent 3-D world).

Two scenes of three keyframes each, six cameras (tiny JPEGs), LIDAR_TOP with lidarseg, one camera sweep between
keyframes, synthetic instance images / point ids, an instance table, splits.json and Occ3D labels. The values
are random but every link is valid, so tests corrupt a copy to exercise each bad-input path.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from langocc.pipeline.records import CAMERA_NAMES, LIDAR_NAME

VERSION = "v1.0-minitest"
W, H = 48, 32
N_POINTS = 64


@dataclass
class MinimalDataroot:
    root: str
    version: str
    occ3d_dir: str
    scene_names: list[str]


def _tok(kind: str, *ids) -> str:
    return f"{kind}-" + "-".join(str(i) for i in ids)


def _quat(rng) -> list[float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return [float(v) for v in q]


def _smooth_image(rng, h: int, w: int) -> np.ndarray:
    """A photo-like image (smooth colour field plus mild noise) so JPEG sizes resemble real camera frames."""
    small = rng.integers(0, 255, (max(h // 64, 2), max(w // 64, 2), 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    img += rng.integers(-3, 4, img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def _sparse_occ(rng) -> dict[str, np.ndarray]:
    """Occ3D-like labels: mostly free (17), a ground layer, a few boxes, and masks that are spatially coherent
    (inside a radius / below a height), so npz sizes and compressibility resemble the real ones."""
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[:, :, 1] = 11
    for _ in range(20):
        x, y = rng.integers(0, 190, 2)
        sem[x : x + rng.integers(3, 10), y : y + rng.integers(3, 10), 2 : 2 + rng.integers(2, 8)] = rng.integers(1, 17)
    x, y, z = np.meshgrid(np.arange(200) - 99.5, np.arange(200) - 99.5, np.arange(16), indexing="ij")
    r = np.hypot(x, y)
    mask_lidar = ((r < 60 + 10 * rng.random()) & (z < 10)).astype(np.uint8)
    mask_camera = ((r < 80) & (z < 8 + (x > 0))).astype(np.uint8)
    return {"semantics": sem, "mask_lidar": mask_lidar, "mask_camera": mask_camera}


def write_minimal_dataroot(
    root: str,
    n_scenes: int = 2,
    n_keyframes: int = 3,
    seed: int = 0,
    width: int = W,
    height: int = H,
    n_points: int = N_POINTS,
    realistic: bool = False,
) -> MinimalDataroot:
    """Write the dataroot; ``realistic`` makes photo-like JPEGs and mostly-free Occ3D grids (for benchmarks)."""
    rng = np.random.default_rng(seed)
    W, H, N_POINTS = width, height, n_points
    tables: dict[str, list[dict]] = {
        k: [] for k in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
                        "sample_annotation", "sample_data", "scene", "sensor", "visibility", "lidarseg")
    }
    tables["category"].append({"token": "cat-0", "name": "vehicle.car", "description": "", "index": 17})
    tables["visibility"].append({"token": "1", "level": "v0-40", "description": ""})
    tables["attribute"].append({"token": "attr-0", "name": "vehicle.moving", "description": ""})
    tables["log"].append({"token": "log-0", "logfile": "logA", "vehicle": "v", "date_captured": "2026-01-01", "location": "synthtown"})
    tables["map"].append({"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior", "filename": "maps/m.png"})
    channels = list(CAMERA_NAMES) + [LIDAR_NAME]
    cs_tok = {}
    for c in channels:
        tables["sensor"].append({"token": _tok("sensor", c), "channel": c, "modality": "lidar" if c == LIDAR_NAME else "camera"})
        K = [[40.0 + rng.uniform(), 0.0, W / 2], [0.0, 40.0 + rng.uniform(), H / 2], [0.0, 0.0, 1.0]] if c != LIDAR_NAME else []
        cs_tok[c] = _tok("cs", c)
        tables["calibrated_sensor"].append(
            {"token": cs_tok[c], "sensor_token": _tok("sensor", c), "translation": rng.normal(size=3).tolist(),
             "rotation": _quat(rng), "camera_intrinsic": K}
        )
    instances = []
    occ3d_dir = os.path.join(root, "gts")
    names = []
    t0 = 1_600_000_000_000_000
    for s in range(n_scenes):
        name = f"scene-{s:04d}"
        names.append(name)
        sample_tokens = [_tok("sample", s, k) for k in range(n_keyframes)]
        tables["scene"].append(
            {"token": _tok("scene", s), "name": name, "description": f"scene {s}", "log_token": "log-0",
             "nbr_samples": n_keyframes, "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1]}
        )
        instances.append({"id": s * 10 + 1, "description": "a red hatchback", "occ3d_class": 4, "lidarseg_index": 17, "scene": name})
        instances.append({"id": s * 10 + 2, "description": "an oak tree", "occ3d_class": 16, "lidarseg_index": 30, "scene": name})
        prev_sd = {c: "" for c in channels}
        sd_rows: dict[str, list[dict]] = {c: [] for c in channels}
        for k, st in enumerate(sample_tokens):
            t_sample = t0 + s * 100_000_000 + k * 500_000
            tables["sample"].append(
                {"token": st, "timestamp": t_sample, "scene_token": _tok("scene", s),
                 "prev": sample_tokens[k - 1] if k else "", "next": sample_tokens[k + 1] if k + 1 < n_keyframes else ""}
            )
            for ci, c in enumerate(channels):
                specs = [(True, t_sample + (0 if c == LIDAR_NAME else 10_000 + 1000 * ci))]
                if c == "CAM_FRONT" and k + 1 < n_keyframes:
                    specs.append((False, t_sample + 250_000))  # one camera sweep between keyframes
                for is_key, t in specs:
                    sd = _tok("sd", s, k, c, int(is_key))
                    ep = _tok("ego", s, k, c, int(is_key))
                    tables["ego_pose"].append({"token": ep, "timestamp": t, "translation": rng.normal(size=3).tolist(), "rotation": _quat(rng)})
                    folder = "samples" if is_key else "sweeps"
                    if c == LIDAR_NAME:
                        fname = f"{folder}/{c}/logA__{c}__{t}.pcd.bin"
                        pts = rng.normal(size=(N_POINTS, 5)).astype(np.float32)
                        _write(root, fname, pts.tobytes())
                        seg = f"lidarseg/{VERSION}/{sd}_lidarseg.bin"
                        _write(root, seg, rng.integers(0, 32, N_POINTS, dtype=np.uint8).tobytes())
                        tables["lidarseg"].append({"token": _tok("ls", sd), "sample_data_token": sd, "filename": seg})
                        _write(root, f"synthetic/instances/{c}/logA__{c}__{t}.bin",
                               rng.integers(0, 3, N_POINTS).astype(np.uint16).tobytes())
                        width = height = 0
                    else:
                        fname = f"{folder}/{c}/logA__{c}__{t}.jpg"
                        img = _smooth_image(rng, H, W) if realistic else rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
                        _write(root, fname, cv2.imencode(".jpg", img)[1].tobytes())
                        inst = rng.integers(0, 3, (H, W)).astype(np.uint16)
                        if realistic:  # piecewise-constant ids, like a rendered instance map
                            inst = cv2.resize(rng.integers(0, 40, (H // 32, W // 32)).astype(np.uint16), (W, H), interpolation=cv2.INTER_NEAREST)
                        _write(root, f"synthetic/instances/{c}/logA__{c}__{t}.png", cv2.imencode(".png", inst)[1].tobytes())
                        width, height = W, H
                    row = {"token": sd, "sample_token": st, "ego_pose_token": ep, "calibrated_sensor_token": cs_tok[c],
                           "timestamp": t, "fileformat": "pcd" if c == LIDAR_NAME else "jpg", "is_key_frame": is_key,
                           "height": height, "width": width, "filename": fname, "prev": prev_sd[c], "next": ""}
                    if sd_rows[c]:
                        sd_rows[c][-1]["next"] = sd
                    prev_sd[c] = sd
                    sd_rows[c].append(row)
            occ = _sparse_occ(rng) if realistic else {
                "semantics": rng.integers(0, 18, (200, 200, 16), dtype=np.uint8),
                "mask_lidar": rng.integers(0, 2, (200, 200, 16), dtype=np.uint8),
                "mask_camera": rng.integers(0, 2, (200, 200, 16), dtype=np.uint8),
            }
            path = os.path.join(occ3d_dir, name, st, "labels.npz")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            np.savez_compressed(path, **occ)
        for c in channels:
            tables["sample_data"].extend(sd_rows[c])
    os.makedirs(os.path.join(root, VERSION), exist_ok=True)
    for name, rows in tables.items():
        with open(os.path.join(root, VERSION, f"{name}.json"), "w") as f:
            json.dump(rows, f)
    _write(root, "synthetic/instances.json", json.dumps(instances).encode())
    _write(root, "splits.json", json.dumps({"train": names[:-1], "val": names[-1:]}).encode())
    return MinimalDataroot(root=root, version=VERSION, occ3d_dir=occ3d_dir, scene_names=names)


def _write(root: str, rel: str, data: bytes) -> None:
    path = os.path.join(root, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)


def load_table(root: str, name: str, version: str = VERSION) -> list[dict]:
    with open(os.path.join(root, version, f"{name}.json")) as f:
        return json.load(f)


def save_table(root: str, name: str, rows: list[dict], version: str = VERSION) -> None:
    with open(os.path.join(root, version, f"{name}.json"), "w") as f:
        json.dump(rows, f)
