"""The oracle teacher on the tiny synthetic world: degradations, grounding, refusals."""
from __future__ import annotations

import copy
import dataclasses

import cv2
import numpy as np
import pytest

from langocc.errors import DataError
from langocc.pipeline.mcap_reader import list_scenes, open_scene
from langocc.pipeline.records import SceneInfo
from langocc.pipeline.teachers.base import TeacherView


def _with(teacher, **changes):
    t = copy.copy(teacher)
    t.config = dataclasses.replace(teacher.config, **changes)
    return t


def _first_view(tiny_mcap_dir):
    with open_scene(list_scenes(str(tiny_mcap_dir))[0]) as scene:
        info = scene.info
        kf = next(scene.keyframes())
    cam = kf.cameras["CAM_FRONT"]
    rgb = cv2.imdecode(np.frombuffer(cam.jpeg, np.uint8), cv2.IMREAD_COLOR)
    ids = cv2.imdecode(np.frombuffer(cam.instance_png, np.uint8), cv2.IMREAD_UNCHANGED)
    return info, rgb, ids


def test_degradations_and_determinism(oracle_teacher, tiny_mcap_dir):
    info, rgb, ids = _first_view(tiny_mcap_dir)
    oracle_teacher.begin_scene(info)
    view = TeacherView(rgb, "scene/sample/CAM_FRONT", instance_ids=ids)
    a = oracle_teacher.encode_images([view])[0]
    b = oracle_teacher.encode_images([view])[0]
    assert np.array_equal(a, b)  # seeded by the view key
    other = oracle_teacher.encode_images([TeacherView(rgb, "scene/sample/CAM_BACK", instance_ids=ids)])[0]
    assert not np.array_equal(a, other)  # per-view noise
    H, W = ids.shape
    assert a.shape == (H // 8, W // 8, 384) and np.allclose(np.linalg.norm(a, axis=-1), 1, atol=1e-5)
    sharp = _with(oracle_teacher, bleed_sigma=0.0, noise_std=0.0, view_bias=0.0, confusion_rate=0.0,
                  grounding="description")
    sharp.begin_scene(info)
    s = sharp.encode_images([view])[0]
    # without noise a cell covering a single instance is exactly that instance's description embedding
    cell = ids[:8 * (H // 8), :8 * (W // 8)].reshape(H // 8, 8, W // 8, 8).transpose(0, 2, 1, 3).reshape(
        H // 8, W // 8, 64)
    pure = (cell == cell[..., :1]).all(-1)
    i, j = np.argwhere(pure & (cell[..., 0] != 0))[0]
    desc = [r["description"] for r in info.instances if r["id"] == cell[i, j, 0]][0]
    assert np.allclose(s[i, j], oracle_teacher.encode_text_raw([desc])[0], atol=1e-5)
    assert np.abs(s - a).max() > 0.01  # noise / bleed change the map


def test_refuses_data_without_instances(oracle_teacher, tiny_mcap_dir):
    info, rgb, _ = _first_view(tiny_mcap_dir)
    with pytest.raises(DataError, match="instance table"):
        oracle_teacher.begin_scene(dataclasses.replace(info, instances=None))
    oracle_teacher.begin_scene(info)
    with pytest.raises(DataError, match="no instance image"):
        oracle_teacher.prepare(TeacherView(rgb, "k", instance_ids=None))
    with pytest.raises(DataError, match="not in the scene's instance table"):
        oracle_teacher.prepare(TeacherView(rgb, "k", instance_ids=np.full(rgb.shape[:2], 60000, np.uint16)))
    assert isinstance(info, SceneInfo)


def test_appearance_term_follows_the_pixels_not_the_view(oracle_teacher, tiny_mcap_dir):
    info, rgb, ids = _first_view(tiny_mcap_dir)
    clean = dict(bleed_sigma=0.0, noise_std=0.0, view_bias=0.0, confusion_rate=0.0)
    plain = _with(oracle_teacher, **clean)
    looks = _with(oracle_teacher, appearance=0.5, **clean)
    assert looks.version != plain.version and plain.version == _with(oracle_teacher, appearance=0.0, **clean).version
    looks.begin_scene(info)
    plain.begin_scene(info)
    view = TeacherView(rgb, "scene/sample/CAM_FRONT", instance_ids=ids)
    p = plain.encode_images([view])[0]
    a = looks.encode_images([view])[0]
    H, W = ids.shape
    cell = ids[:8 * (H // 8), :8 * (W // 8)].reshape(H // 8, 8, W // 8, 8).transpose(0, 2, 1, 3).reshape(
        H // 8, W // 8, 64)
    pure = (cell == cell[..., :1]).all(-1) & (cell[..., 0] != 0)
    # inside one instance the plain map is constant; with appearance it varies with the pixels
    iid = np.bincount(cell[..., 0][pure]).argmax()
    same = pure & (cell[..., 0] == iid)
    assert same.sum() >= 4
    # (cells are 8x8 blocks only approximately when H, W are not multiples of 8)
    assert np.abs(p[same] - p[same][0]).max() < 0.01
    assert np.abs(a[same] - a[same][0]).max() > 0.05
    # it tilts the feature by at most arcsin(0.5) = 30 degrees: the description still dominates
    cos = (p[pure] * a[pure]).sum(-1)
    assert cos.min() > np.cos(np.pi / 6) - 1e-4 and cos.mean() < 0.999
    # a function of the pixels only: another view key with the same pixels gives the same map (no per-view draw)
    b = looks.encode_images([TeacherView(rgb, "other/key/CAM_BACK", instance_ids=ids)])[0]
    assert np.allclose(a, b, atol=1e-6)
    # and other pixels give another map for the same instance ids
    c = looks.encode_images([TeacherView(255 - rgb, "scene/sample/CAM_FRONT", instance_ids=ids)])[0]
    assert np.abs(c[same] - a[same]).max() > 0.01


def test_visible_grounding_embeds_what_the_pixels_show(oracle_teacher, tiny_mcap_dir):
    from langocc.pipeline.formats.phrases import PHRASES

    info, rgb, ids = _first_view(tiny_mcap_dir)
    assert oracle_teacher.config.grounding == "visible"  # the default: a teacher that knows what the pixels show
    seen = _with(oracle_teacher)
    oracle_teacher = _with(oracle_teacher, grounding="description")
    assert seen.version != oracle_teacher.version == _with(seen, grounding="description").version
    # two red cars with different descriptions, a blue car, and a building: fabricated records on the tiny scene
    base = {k: v for k, v in info.instances[0].items() if k not in ("id", "kind", "description", "colour")}
    recs = [dict(base, id=1, kind="car", description="a red hatchback", colour="red", occ3d_class=1),
            dict(base, id=2, kind="car", description="a red coupe", colour="red", occ3d_class=1),
            dict(base, id=3, kind="car", description="a blue hatchback", colour="blue", occ3d_class=1),
            dict(base, id=4, kind="building", description="a glass office tower", colour=None, occ3d_class=15)]
    scene = dataclasses.replace(info, instances=recs)
    seen.begin_scene(scene)
    emb = seen._table.emb
    red = oracle_teacher.encode_text_raw([t.replace("{c}", "red") for t in PHRASES["car"]]).mean(0)
    assert np.allclose(emb[1], red / np.linalg.norm(red), atol=1e-5)
    assert np.array_equal(emb[1], emb[2]) and not np.allclose(emb[1], emb[3], atol=1e-3)
    tower = oracle_teacher.encode_text_raw(PHRASES["building"]).mean(0)
    assert np.allclose(emb[4], tower / np.linalg.norm(tower), atol=1e-5)
    # the default grounding keeps each instance's own description
    oracle_teacher.begin_scene(scene)
    own = oracle_teacher._table.emb
    assert np.allclose(own[2], oracle_teacher.encode_text_raw(["a red coupe"])[0], atol=1e-6)
    assert not np.allclose(own[1], own[2], atol=1e-3)
    # a table written before synthetic_instances.v2 has no colour: refused with the remedy
    old = dataclasses.replace(info, instances=[{k: v for k, v in r.items() if k != "colour"} for r in recs])
    with pytest.raises(DataError, match="synthetic_instances.v2"):
        seen.begin_scene(old)
    with pytest.raises(DataError, match="instance 1: kind 'car' has coloured templates but no colour"):
        seen.begin_scene(dataclasses.replace(info, instances=[dict(recs[0], colour=None)]))
    with pytest.raises(ValueError, match="grounding"):
        type(oracle_teacher)(dataclasses.replace(oracle_teacher.config, grounding="hidden"))
