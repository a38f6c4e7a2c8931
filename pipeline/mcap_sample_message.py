"""The protobuf message of the ``/sample`` topic (``langocc.Sample``), built from the layout's field list.

The layout (``schemas/mcap_topics.v3.json``, ``sample_message``) lists the fields of ``langocc.Sample`` and of
its repeated ``langocc.SampleSensor``; field numbers are list positions + 1. The message classes are made at
run time from a ``FileDescriptorProto`` (no generated code), and the file's schema record holds the
``FileDescriptorSet``, so stock protobuf decoders (``mcap_protobuf.decoder.DecoderFactory``, Foxglove) read it like
the Foxglove messages.
"""
from __future__ import annotations

import functools
import json
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_TYPES = {
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "int32": descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
}


def _message_proto(spec: dict, package: str) -> descriptor_pb2.DescriptorProto:
    msg = descriptor_pb2.DescriptorProto(name=spec["name"][len(package) + 1:])
    for number, (name, type_name, *label) in enumerate(spec["fields"], start=1):
        f = msg.field.add(name=name, number=number)
        f.label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if label == ["repeated"]
                   else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
        if type_name in _TYPES:
            f.type = _TYPES[type_name]
        else:
            f.type, f.type_name = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE, "." + type_name
    return msg


@functools.lru_cache(maxsize=None)
def _classes(file_name: str, package: str, sample: str, sensor: str) -> tuple[type, type]:
    spec, sensor_spec = json.loads(sample), json.loads(sensor)
    fdp = descriptor_pb2.FileDescriptorProto(name=file_name, package=package, syntax="proto3")
    fdp.message_type.append(_message_proto(sensor_spec, package))
    fdp.message_type.append(_message_proto(spec, package))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return (message_factory.GetMessageClass(pool.FindMessageTypeByName(spec["name"])),
            message_factory.GetMessageClass(pool.FindMessageTypeByName(sensor_spec["name"])))


def sample_classes(layout: dict[str, Any]) -> tuple[type, type]:
    """(Sample, SampleSensor) message classes of a layout's ``sample_message`` (built once per process)."""
    spec = layout["sample_message"]
    return _classes(spec["file"], spec["package"], json.dumps(spec["sample"], sort_keys=True),
                    json.dumps(spec["sensor"], sort_keys=True))


def sample_message(layout: dict[str, Any], entry: dict) -> Any:
    """The ``langocc.Sample`` of a keyframe entry (the dict of the ``keyframes`` metadata): its scalar fields, and
    ``sensors`` as one SampleSensor per channel (``channel`` = the entry's key), in the entry's order."""
    Sample, Sensor = sample_classes(layout)
    sensor_fields = [f[0] for f in layout["sample_message"]["sensor"]["fields"] if f[0] != "channel"]
    scalars = {f[0]: entry[f[0]] for f in layout["sample_message"]["sample"]["fields"] if f[0] != "sensors"}
    sensors = [Sensor(channel=c, **{k: s[k] for k in sensor_fields}) for c, s in entry["sensors"].items()]
    return Sample(**scalars, sensors=sensors)
