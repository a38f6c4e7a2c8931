"""Embedding free text into a cache's feature space (``langocc embed-text``, the evaluator's queries).

``embed_texts(texts, cache_dir)`` rebuilds the teacher the cache was written with (``CacheMeta.teacher_config``),
checks it is the same feature space (teacher id), embeds the texts with its text encoder (templates averaged) and,
for a reduced cache, applies the cache's reducer: ``normalize(e U)``. The result lives in the space of
``FeatureCache.text_embeddings()`` and of the cached image features.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from langocc.errors import DataError
from langocc.pipeline.teachers import Teacher, build_teacher


def teacher_for_cache(cache) -> Teacher:
    """The teacher of a :class:`~langocc.pipeline.feature_cache.FeatureCache` (DataError if the space changed)."""
    config = dict(cache.meta.teacher_config)
    if str(config.get("device", "cpu")).startswith("cuda"):
        import torch

        if not torch.cuda.is_available():  # a cache extracted on a GPU machine, queried on a CPU one
            config["device"] = "cpu"
    teacher = build_teacher(**config)
    if teacher.teacher_id != cache.meta.teacher_id:
        raise DataError(f"{cache.cache_dir}: written by teacher {cache.meta.teacher_id}, but its config now builds "
                        f"{teacher.teacher_id} (other weights?); embed with the original checkpoint")
    return teacher


def cache_reducer(cache):
    """The :class:`~langocc.reducer.Reducer` of a reduced cache (its copy in the cache dir), else None."""
    if cache.meta.reducer_id is None:
        return None
    from langocc.reducer import Reducer

    info = cache.manifest.get("reducer") or {}
    path = Path(cache.cache_dir) / info.get("file", "reducer.pt")
    if not path.is_file():
        raise DataError(f"{path}: missing; the reduced cache needs its reducer to embed free text")
    reducer = Reducer.load(path)
    if reducer.reducer_id != cache.meta.reducer_id:
        raise DataError(f"{path}: reducer {reducer.reducer_id}, the cache was written with {cache.meta.reducer_id}")
    return reducer


def embed_texts(texts: Sequence[str], cache_dir: Union[str, Path, None] = None, teacher: Optional[Teacher] = None,
                templates: bool = True) -> np.ndarray:
    """(Q, L) float32 L2-normalised embeddings of ``texts`` in the cache's space (or a given teacher's space).

    ``templates=False`` embeds the texts verbatim (no prompt templates).
    """
    reducer = None
    if cache_dir is not None:
        from langocc.pipeline.feature_cache import FeatureCache

        cache = FeatureCache(cache_dir)
        teacher = teacher or teacher_for_cache(cache)
        if teacher.teacher_id != cache.meta.teacher_id:
            raise DataError(f"teacher {teacher.teacher_id} is not the cache's ({cache.meta.teacher_id})")
        reducer = cache_reducer(cache)
    if teacher is None:
        raise ValueError("embed_texts needs cache_dir or teacher")
    emb = teacher.encode_text(list(texts)) if templates else teacher.encode_text_raw(list(texts))
    if reducer is not None:
        emb = reducer.reduce(emb)
    return np.asarray(emb, dtype=np.float32)
