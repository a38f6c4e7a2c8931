"""Value ranges of the config (langocc/config_checks.py): every numeric field has one, the presets lie inside, and a
value outside is a ConfigError naming the key."""
from __future__ import annotations

import dataclasses
import typing

import pytest

from langocc.config import CONFIG_DIR, ExperimentConfig, load_config
from langocc.config_checks import RANGES, RELATIONS, Range
from langocc.errors import ConfigError


def _numeric_fields(cls=ExperimentConfig, prefix: str = "") -> list[str]:
    """Dotted keys of every int / float field (tuples of them and Optionals included)."""
    out = []
    for name, tp in typing.get_type_hints(cls).items():
        key = f"{prefix}{name}"
        if dataclasses.is_dataclass(tp):
            out += _numeric_fields(tp, key + ".")
            continue
        args = {a for a in typing.get_args(tp) if a is not type(None)} if typing.get_origin(tp) else {tp}
        for a in list(args):
            args |= {b for b in typing.get_args(a) if b is not Ellipsis}
        if args & {int, float}:
            out.append(key)
    return out


def test_every_numeric_field_has_a_range_and_every_range_a_field():
    fields = set(_numeric_fields())
    missing = sorted(fields - set(RANGES))
    assert not missing, f"add a range to langocc/config_checks.py RANGES for: {missing}"
    assert not sorted(set(RANGES) - fields), "RANGES names keys the config does not have"
    cfg = load_config("tiny")
    for keys, _, _ in RELATIONS:
        for key in keys:  # a relation may also name a non-numeric field
            node = cfg
            for part in key.split("."):
                assert hasattr(node, part), f"RELATIONS names {key}, which the config does not have"
                node = getattr(node, part)


@pytest.mark.parametrize("preset", sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
def test_every_preset_is_in_range(preset):
    load_config(preset)


def _outside(rng: Range) -> float:
    if rng.lo is not None:
        return rng.lo if rng.lo_open else rng.lo - 1
    if rng.hi is not None:
        return rng.hi if rng.hi_open else rng.hi + 1
    return float("nan")


def _set(key: str, value) -> dict:
    *sections, name = key.split(".")
    node = out = {}
    for s in sections:
        node = node.setdefault(s, {})
    node[name] = value
    return out


def _scalar_type(key: str) -> type:
    """int or float: the scalar type of a numeric field (of its elements for a tuple)."""
    cls = ExperimentConfig
    *sections, name = key.split(".")
    for s in sections:
        cls = typing.get_type_hints(cls)[s]
    tp = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(tp) if a not in (type(None), Ellipsis)] or [tp]
    while typing.get_origin(args[0]):
        args = [a for a in typing.get_args(args[0]) if a is not Ellipsis]
    return args[0]


@pytest.mark.parametrize("key", sorted(k for k, r in RANGES.items() if r.lo is not None or r.hi is not None))
def test_a_value_outside_its_range_is_a_config_error_naming_the_key(key):
    current = load_config("tiny")
    for part in key.split("."):
        current = getattr(current, part)
    bad = _scalar_type(key)(_outside(RANGES[key]))
    value = [bad, *current[1:]] if isinstance(current, tuple) else bad
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + r"=.*out of range"):
        load_config("tiny", _set(key, value))


@pytest.mark.parametrize("override, key", [
    ({"grid": {"bounds": [1.0, -1.0, -1.0, 0.0, 1.0, 1.0]}}, "grid.bounds"),
    ({"model": {"depth_bins": [10.0, 5.0, 0.5]}}, "model.depth_bins"),
    ({"data": {"augment": {"ida_resize": [0.1, 0.0]}}}, "data.augment.ida_resize"),
    ({"render": {"near": 5.0, "far": 5.0}}, "render.near"),
    ({"train": {"min_lr": 1.0}}, "train.min_lr"),
])
def test_relations_between_values(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("tiny", override)


def test_unset_optionals_and_inf_nan():
    cfg = load_config("tiny", {"train": {"max_steps": None, "density_init": None}})
    assert cfg.train.max_steps is None
    with pytest.raises(ConfigError, match=r"train\.lr=inf"):
        load_config("tiny", {"train": {"lr": float("inf")}})
    with pytest.raises(ConfigError, match=r"grid\.bounds"):
        load_config("tiny", {"grid": {"bounds": [float("nan"), -1.0, -1.0, 1.0, 1.0, 1.0]}})
