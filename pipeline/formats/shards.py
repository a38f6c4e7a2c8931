"""Which shard a scene belongs to: the split of scenes across machines that ingest and extract-features share."""
from __future__ import annotations

import hashlib


def shard_of(scene_name: str, num_shards: int) -> int:
    """Deterministic shard of a scene: ``int(sha1(scene_name)) % num_shards`` (independent of the scene selection)."""
    return int(hashlib.sha1(scene_name.encode()).hexdigest(), 16) % num_shards
