"""The 3D boxes of one keyframe as a ``foxglove.SceneUpdate`` (topic ``annotations`` of layout mcap_topics.v3).

One update per keyframe: a deletion of every earlier entity of the topic, then one entity per box, id = its
instance token (so Foxglove tracks an object across keyframes), in the world frame, holding

* a cube: pose = the box centre ``translation`` and ``rotation`` (nuScenes w, x, y, z -> Foxglove x, y, z, w),
  size = (l, w, h) from nuScenes' ``size`` = [w, l, h] (the box's x axis points along its length);
* a text label (the category name) at the top face centre ``translation + (0, 0, h / 2)``, billboarded;
* metadata ``category``, ``instance_token``, ``sample_annotation_token``.

Colour: the Occ3D palette (:data:`langocc.occ3d_colors.OCC3D_COLORS`) of the category's Occ3D class (the
lidarseg 32 -> 16 mapping), grey for classes without one, alpha :data:`ALPHA`.

The message is serialised from parts: the fields that depend only on the keyframe or the category are
serialised once with the protobuf classes and cached, the per-box doubles are packed with :mod:`struct` (every
double written, zeros included), so an entity costs a few microseconds instead of ~20 for the nested message
objects; the bytes parse to the same message as building it from the classes (tested).
"""
from __future__ import annotations

import functools
import struct

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive

from langocc.occ3d_colors import OCC3D_COLORS
from langocc.pipeline.mcap_writer_payloads import stamp, varint
from langocc.pipeline.synth.constants import LIDARSEG_CATEGORIES, LIDARSEG_TO_OCC3D

ALPHA = 0.5
"""Opacity of the cubes (the points inside stay visible)."""
OTHER_RGB = (160, 160, 160)
"""Colour of the categories without an Occ3D object class (animal, debris, ...; Occ3D's 'others' is black)."""
FONT_SIZE = 14.0
"""Label size in screen pixels (scale-invariant)."""

_VEC3 = struct.Struct("<BdBdBd")  # Vector3 x, y, z (fields 1-3, doubles)
_QUAT = struct.Struct("<BdBdBdBd")  # Quaternion x, y, z, w (fields 1-4, doubles)


def category_rgb(category: str) -> tuple[int, int, int]:
    """RGB (0..255) of a nuScenes category name: the Occ3D palette colour of its Occ3D class, else :data:`OTHER_RGB`."""
    index = LIDARSEG_CATEGORIES.index(category) if category in LIDARSEG_CATEGORIES else -1
    occ3d = LIDARSEG_TO_OCC3D[index] if index >= 0 else 0
    return tuple(int(v) for v in OCC3D_COLORS[occ3d]) if occ3d else OTHER_RGB


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field (tag, length, bytes) of a field number below 16."""
    n = len(payload)
    return (bytes((number << 3 | 2, n)) if n < 128 else bytes((number << 3 | 2,)) + varint(n)) + payload


def _vec3(x: float, y: float, z: float) -> bytes:
    return _VEC3.pack(0x09, x, 0x11, y, 0x19, z)


@functools.lru_cache(maxsize=256)
def _category_parts(category: str) -> tuple[bytes, bytes, bytes]:
    """(cube colour field, text fields after the pose, metadata 'category' field) of a category."""
    r, g, b = (c / 255.0 for c in category_rgb(category))
    colour = _field(3, Color(r=r, g=g, b=b, a=ALPHA).SerializeToString())
    text = TextPrimitive(billboard=True, font_size=FONT_SIZE, scale_invariant=True, color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                         text=category).SerializeToString()
    return colour, text, _field(6, KeyValuePair(key="category", value=category).SerializeToString())


_TEXT_ORIENTATION = _field(2, _QUAT.pack(0x09, 0.0, 0x11, 0.0, 0x19, 0.0, 0x21, 1.0))


def scene_update_bytes(t_us: int, boxes: list[dict], frame_id: str) -> bytes:
    """The serialised SceneUpdate of one keyframe's boxes (dicts of
    :class:`~langocc.pipeline.nuscenes.annotations.AnnotationIndex`)."""
    ts = stamp(t_us)
    head = SceneEntity(timestamp=ts, frame_id=frame_id).SerializeToString()
    locked = SceneEntity(frame_locked=True).SerializeToString()
    out = [_field(1, SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletion.ALL).SerializeToString())]
    for b in boxes:
        (x, y, z), (w_, l_, h_), (qw, qx, qy, qz) = b["translation"], b["size"], b["rotation"]
        colour, text_tail, category_meta = _category_parts(b["category"])
        pose = _field(1, _vec3(x, y, z)) + _field(2, _QUAT.pack(0x09, qx, 0x11, qy, 0x19, qz, 0x21, qw))
        cube = _field(1, pose) + _field(2, _vec3(l_, w_, h_)) + colour
        text = _field(1, _field(1, _vec3(x, y, z + h_ / 2)) + _TEXT_ORIENTATION) + text_tail
        entity = b"".join((
            head, _field(3, b["instance_token"].encode()), locked, category_meta,
            _field(6, _field(1, b"instance_token") + _field(2, b["instance_token"].encode())),
            _field(6, _field(1, b"sample_annotation_token") + _field(2, b["token"].encode())),
            _field(8, cube), _field(13, text),
        ))
        out.append(_field(2, entity))
    return b"".join(out)
