"""Fixtures of the feature tests: one oracle teacher per session (loading the sentence model takes seconds)."""
from __future__ import annotations

import pytest
from fixtures.cache import TINY_ORACLE_OPTIONS


@pytest.fixture(scope="session")
def oracle_teacher():
    """The oracle teacher with the tiny cache's settings (same maps as ``tiny_cache_dir``)."""
    from langocc.pipeline.teachers import build_teacher

    return build_teacher("oracle", **TINY_ORACLE_OPTIONS)
