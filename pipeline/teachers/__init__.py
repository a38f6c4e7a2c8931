"""Dense vision-language teachers (one interface, :class:`~langocc.pipeline.teachers.base.Teacher`) and a registry.

``build_teacher("oracle", stride=8, ...)`` / ``build_teacher("maskclip", checkpoint="ViT-B-16.pt", ...)``;
``build_teacher(**cache_meta.teacher_config)`` rebuilds the teacher a cache was written with.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from langocc.errors import ConfigError
from langocc.pipeline.teachers.base import Teacher, TeacherView


def _oracle(**options: Any) -> Teacher:
    from langocc.pipeline.teachers.oracle import OracleConfig, OracleTeacher

    device = options.pop("device", "cpu")
    return OracleTeacher(_config(OracleConfig, options), device=device)


def _maskclip(**options: Any) -> Teacher:
    import importlib.util

    if importlib.util.find_spec("open_clip") is None:
        raise ConfigError("the maskclip teacher needs open_clip, an optional dependency: pip install 'langocc[maskclip]'")
    from langocc.pipeline.teachers.maskclip import MaskCLIPConfig, MaskCLIPTeacher

    return MaskCLIPTeacher(_config(MaskCLIPConfig, options))


TEACHERS = {"oracle": _oracle, "maskclip": _maskclip}
"""Registry: teacher name -> factory(**options)."""


def _config(cls, options: dict):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} option(s) {unknown}; known: {sorted(names)}")
    for key in ("input_size",):
        if options.get(key) is not None:
            options[key] = tuple(int(v) for v in options[key])
    return cls(**options)


def build_teacher(teacher: str, **options: Any) -> Teacher:
    """Instantiate a registered teacher by name with its config options."""
    if teacher not in TEACHERS:
        raise ConfigError(f"unknown teacher {teacher!r}; known: {sorted(TEACHERS)}")
    return TEACHERS[teacher](**options)


__all__ = ["Teacher", "TeacherView", "TEACHERS", "build_teacher"]
