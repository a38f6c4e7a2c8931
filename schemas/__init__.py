"""Versioned, machine-readable layouts shared by writers and readers.

Every schema lives once, as a JSON file in this package; writers and readers both call
:func:`load_schema` so the layout cannot drift between them.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any


class SchemaError(ValueError):
    """A file does not match the schema (name, version) it claims."""


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict[str, Any]:
    """Load ``schemas/<name>.json`` (e.g. ``"mcap_topics.v1"``) from the installed package."""
    path = resources.files(__name__).joinpath(f"{name}.json")
    if not path.is_file():
        raise SchemaError(f"unknown schema {name!r} (no {name}.json in langocc.schemas)")
    return json.loads(path.read_text())
