"""The ingested MCAPs as the official tools read them: mcap's readers with CRC validation and only the protobuf
decoder decode every message; the /markers/annotations boxes are the world's sample_annotation rows."""
from __future__ import annotations

import json
import math

from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

from langocc.pipeline.mcap_writer_boxes import ALPHA, category_rgb

VERSION = "v1.0-synth"


def _table(root, name):
    return json.loads((root / VERSION / f"{name}.json").read_text())


def _decoded(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages()]


def test_every_message_decodes_with_the_stock_protobuf_decoder(tiny_mcap_dir):
    for path in sorted(tiny_mcap_dir.glob("*.mcap")):
        decoded = _decoded(path)
        topics = {t for t, _, _ in decoded}
        assert {"/sample", "/markers/annotations", "/tf", "/LIDAR_TOP", "/occupancy/gt", "/CAM_FRONT/image"} <= topics
        with open(path, "rb") as f:  # the streaming reader: every chunk, read in file order
            assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == len(decoded)
        with open(path, "rb") as f:
            entries = json.loads(next(m for m in make_reader(f).iter_metadata() if m.name == "keyframes").metadata["json"])
        samples = [d for t, _, d in decoded if t == "/sample"]
        assert [s.sample_token for s in samples] == [e["sample_token"] for e in entries]
        for s, e in zip(samples, entries):
            assert (s.scene_name, s.index, s.timestamp_us, s.split, s.has_occ) == (e["scene_name"], e["index"], e["timestamp_us"], e["split"], e["has_occ"])
            assert {x.channel: (x.sample_data_token, x.timestamp_us, x.filename) for x in s.sensors} == \
                {c: (v["sample_data_token"], v["timestamp_us"], v["filename"]) for c, v in e["sensors"].items()}


def test_scene_update_boxes_match_sample_annotation(tiny_dataroot, tiny_mcap_dir):
    anns = _table(tiny_dataroot, "sample_annotation")
    category = {c["token"]: c["name"] for c in _table(tiny_dataroot, "category")}
    category_of = {i["token"]: category[i["category_token"]] for i in _table(tiny_dataroot, "instance")}
    samples = {s["token"]: s for s in _table(tiny_dataroot, "sample")}
    n_boxes = 0
    for path in sorted(tiny_mcap_dir.glob("*.mcap")):
        updates = [(t, d) for topic, t, d in _decoded(path) if topic == "/markers/annotations"]
        with open(path, "rb") as f:
            entries = json.loads(next(m for m in make_reader(f).iter_metadata() if m.name == "keyframes").metadata["json"])
        assert len(updates) == len(entries)
        for (t_ns, upd), e in zip(updates, entries):
            assert t_ns == samples[e["sample_token"]]["timestamp"] * 1000
            assert len(upd.deletions) == 1 and upd.deletions[0].type == upd.deletions[0].ALL
            rows = {a["instance_token"]: a for a in anns if a["sample_token"] == e["sample_token"]}
            assert rows and {ent.id for ent in upd.entities} == set(rows)
            for ent in upd.entities:
                a, (cube,) = rows[ent.id], ent.cubes
                assert ent.frame_id == "world" and ent.timestamp.seconds * 10**9 + ent.timestamp.nanos == t_ns
                p, q, s = cube.pose.position, cube.pose.orientation, cube.size
                assert all(math.isclose(u, v, abs_tol=1e-9) for u, v in zip((p.x, p.y, p.z), a["translation"]))
                assert all(math.isclose(u, v, abs_tol=1e-9) for u, v in zip((q.w, q.x, q.y, q.z), a["rotation"]))
                assert all(math.isclose(u, v, abs_tol=1e-9) for u, v in zip((s.y, s.x, s.z), a["size"]))  # [w, l, h]
                rgb = category_rgb(category_of[ent.id])
                assert [round(c * 255) for c in (cube.color.r, cube.color.g, cube.color.b)] == list(rgb)
                assert math.isclose(cube.color.a, ALPHA)
                assert ent.texts[0].text == category_of[ent.id]
                assert {kv.key: kv.value for kv in ent.metadata}["sample_annotation_token"] == a["token"]
                n_boxes += 1
    assert n_boxes == len(anns)
