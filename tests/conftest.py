"""Shared session fixtures: a tiny synthetic world and each stage's outputs built from it, once per test run.

Each stage's fixtures live in ``tests/fixtures/<stage>.py`` (owned with that stage's code):
``world`` (tiny_dataroot), ``mcap`` (tiny_mcap_dir), ``cache`` (tiny_cache_dir), ``model`` (tiny_run_dir).
"""
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
sys.path.insert(0, os.path.dirname(__file__))

from fixtures.world import *  # noqa: E402,F401,F403
from fixtures.mcap import *  # noqa: E402,F401,F403
from fixtures.cache import *  # noqa: E402,F401,F403
from fixtures.model import *  # noqa: E402,F401,F403
