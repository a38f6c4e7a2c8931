"""Random byte flips in a scene MCAP: the reader either fails with one line naming the file or returns exactly what
it returns for the intact file (the flip hit bytes it never uses). Never silently different data."""
from __future__ import annotations

import hashlib
import random

import numpy as np

from langocc.errors import LangOccError
from langocc.pipeline.mcap_reader import open_scene

N_FLIPS = 100
SEED = 0


def reader_digest(path) -> str:
    """sha256 over everything the reader returns: scene info, metadata and every field of every keyframe."""
    h = hashlib.sha256()

    def add(*values) -> None:
        for v in values:
            h.update(b"-" if v is None else (v if isinstance(v, bytes) else np.ascontiguousarray(v).tobytes()
                                               if isinstance(v, np.ndarray) else repr(v).encode()))

    with open_scene(str(path)) as scene:
        add(sorted(vars(scene.info).items(), key=str), sorted(scene.metadata.items()))
        for kf in scene.keyframes():
            add(kf.scene_token, kf.scene_name, kf.sample_token, kf.index, kf.timestamp_us, kf.split,
                sorted(kf.extras["sample"].items(), key=str))
            for name, cam in kf.cameras.items():
                add(name, cam.sample_data_token, cam.timestamp_us, cam.width, cam.height, bytes(cam.jpeg),
                    None if cam.instance_png is None else bytes(cam.instance_png), cam.K, cam.T_world_ego, cam.T_ego_cam)
            lid = kf.lidar
            add(lid.sample_data_token, lid.timestamp_us, lid.points, lid.T_world_ego, lid.T_ego_lidar, lid.lidarseg,
                lid.instance_ids)
            if kf.occ is not None:
                add(kf.occ.semantics, kf.occ.mask_lidar, kf.occ.mask_camera)
    return h.hexdigest()


def flip_outcomes(src, work, n: int, seed: int) -> dict[str, list]:
    """Flip one byte (XOR with a random non-zero value) at ``n`` random offsets of ``src``, one copy each, and
    read the copy: {"error": [(offset, message)], "identical": [offset], "different": [offset]}."""
    data = src.read_bytes()
    reference = reader_digest(src)
    rng = random.Random(seed)
    out: dict[str, list] = {"error": [], "identical": [], "different": []}
    path = work / src.name
    for _ in range(n):
        offset, mask = rng.randrange(len(data)), rng.randrange(1, 256)
        bad = bytearray(data)
        bad[offset] ^= mask
        path.write_bytes(bad)
        try:
            digest = reader_digest(path)
        except LangOccError as exc:
            out["error"].append((offset, str(exc)))
            continue
        out["identical" if digest == reference else "different"].append(offset)
    return out


def test_no_flip_is_silently_accepted(tiny_mcap_dir, tmp_path):
    src = sorted(tiny_mcap_dir.glob("*.mcap"))[0]
    outcomes = flip_outcomes(src, tmp_path, N_FLIPS, SEED)
    assert outcomes["different"] == [], f"flips at offsets {outcomes['different']} changed the data without an error"
    for offset, message in outcomes["error"]:
        assert str(tmp_path / src.name) in message and "\n" not in message, (offset, message)
    assert len(outcomes["error"]) >= N_FLIPS * 3 // 4  # most bytes are CRC-covered message data
