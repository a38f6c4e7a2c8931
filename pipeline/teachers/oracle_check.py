"""How faithful the oracle teacher is: per-pixel agreement with the instance table (used by tests, benchmarks, docs).

For every non-sky pixel of every camera view of the given scenes, the dense feature
``f(u, v) = normalize(bilinear(map)(u, v))`` (the map convention of :mod:`langocc.pipeline.teachers.base`) is compared

* with the embeddings of all distinct instance descriptions of the scene: *description accuracy* = fraction of pixels
  whose most similar description is the one of the instance at that pixel;
* with the vocabulary prompt embeddings (templates averaged): *class accuracy* = fraction of pixels whose most
  similar prompt belongs to the Occ3D class of the instance at that pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from langocc.pipeline.feature_cache.encoding import sample_map
from langocc.pipeline.teachers.base import TeacherView
from langocc.pipeline.teachers.oracle import OracleTeacher, instance_fields
from langocc.vocabulary import load_vocabulary


@dataclass
class OracleAgreement:
    pixels: int
    description_accuracy: float
    class_accuracy: float


def oracle_agreement(teacher: OracleTeacher, mcap_paths: list[str], max_keyframes: int | None = None,
                     pixel_step: int = 1) -> OracleAgreement:
    """Measure description / class accuracy of the oracle on MCAP scenes (every ``pixel_step``-th pixel)."""
    from langocc.pipeline.mcap_reader import open_scene

    vocab = load_vocabulary()
    prompt_emb = teacher.encode_text(vocab.prompts)
    prompt_occ = np.array(vocab.prompt_occ3d_indices)
    n = hit_desc = hit_cls = 0
    for path in mcap_paths:
        with open_scene(path) as scene:
            teacher.begin_scene(scene.info)
            rows = [instance_fields(r) for r in scene.info.instances]
            descs = sorted({d for _, d, _ in rows})
            desc_emb = teacher.encode_text_raw(descs)
            desc_of = {i: descs.index(d) for i, d, _ in rows}
            occ_of = {i: (-1 if o is None else o) for i, _, o in rows}
            for k, kf in enumerate(scene.keyframes()):
                if max_keyframes is not None and k >= max_keyframes:
                    break
                for name, cam in kf.cameras.items():
                    ids = cv2.imdecode(np.frombuffer(cam.instance_png, np.uint8), cv2.IMREAD_UNCHANGED)
                    rgb = cv2.imdecode(np.frombuffer(cam.jpeg, np.uint8), cv2.IMREAD_COLOR)
                    fmap = teacher.encode_images([TeacherView(rgb, f"{kf.scene_name}/{kf.sample_token}/{name}",
                                                              instance_ids=ids)])[0]
                    H, W = ids.shape
                    vv, uu = np.mgrid[0:H:pixel_step, 0:W:pixel_step]
                    inst = ids[vv, uu].ravel()
                    keep = inst != 0
                    uv = np.stack([uu.ravel(), vv.ravel()], 1)[keep].astype(np.float32)
                    inst = inst[keep]
                    f = sample_map(fmap, uv, (H, W))
                    want_desc = np.array([desc_of[int(i)] for i in inst])
                    want_occ = np.array([occ_of[int(i)] for i in inst])
                    hit_desc += int(((f @ desc_emb.T).argmax(1) == want_desc).sum())
                    hit_cls += int((prompt_occ[(f @ prompt_emb.T).argmax(1)] == want_occ).sum())
                    n += len(inst)
    return OracleAgreement(pixels=n, description_accuracy=hit_desc / max(n, 1), class_accuracy=hit_cls / max(n, 1))
