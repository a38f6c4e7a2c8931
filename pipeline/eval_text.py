"""Text in the feature spaces of a cache and of a model: vocabulary prompts and free-text queries.

Text lives in three spaces that must match the voxel features: the teacher's (``teacher.encode_text``), the
cache's (the teacher's, reduced when the cache was written with a reducer) and the model's (the cache's, reduced
again when the trainer reduced on the fly). Free text is embedded with the cache's teacher and taken through the
same reductions.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from langocc.errors import DataError


class TextSpace:
    """Maps text into the cache's and the model's feature spaces.

    ``cache(x)``: teacher-space embeddings (Q, L) -> cache space (reduced with the cache's reducer if any);
    ``model(x)``: cache-space embeddings -> model space (the checkpoint's on-the-fly reducer if any).
    """

    def __init__(self, cache, checkpoint_state: dict, model_dim: int, cache_reducer_path: Optional[Path] = None):
        self.cache = cache
        self._cache_reducer_path = Path(cache_reducer_path) if cache_reducer_path else None
        self.model_dim = int(model_dim)
        self._teacher = None
        self._cache_reduce: Optional[Callable[[np.ndarray], np.ndarray]] = None  # loaded on first free-text query
        self._model_reduce = checkpoint_reducer(checkpoint_state)
        cache_dim = cache.meta.feature_dim
        if self._model_reduce is None and cache_dim != self.model_dim:
            raise DataError(
                f"model feature dim {self.model_dim} != cache feature dim {cache_dim} and the checkpoint names no "
                f"reducer: evaluate the checkpoint with the cache it was trained on"
            )

    @property
    def reduced(self) -> bool:
        return self._model_reduce is not None or self.cache.meta.reducer_id is not None

    def teacher_text(self, texts: Sequence[str]) -> np.ndarray:
        """(Q, L) teacher-space embeddings of arbitrary texts (the cache's teacher, templates averaged)."""
        if self._teacher is None:
            from langocc.pipeline.text_embed import teacher_for_cache

            self._teacher = teacher_for_cache(self.cache)  # built once: the teacher is slow to load
        return np.asarray(self._teacher.encode_text(list(texts)), dtype=np.float32)

    def to_cache(self, teacher_emb: np.ndarray) -> np.ndarray:
        if self.cache.meta.reducer_id is None:
            return teacher_emb
        if self._cache_reduce is None:
            self._cache_reduce = _cache_reducer(self.cache, self._cache_reducer_path)
        return _normalize(self._cache_reduce(teacher_emb))

    def to_model(self, cache_emb: np.ndarray) -> np.ndarray:
        out = cache_emb if self._model_reduce is None else self._model_reduce(cache_emb)
        out = _normalize(np.asarray(out, dtype=np.float32))
        if out.shape[1] != self.model_dim:
            raise DataError(f"text embeddings have dim {out.shape[1]}, the model predicts {self.model_dim}")
        return out

    def cache_text(self, texts: Sequence[str]) -> np.ndarray:
        return self.to_cache(self.teacher_text(texts))

    def model_text(self, texts: Sequence[str]) -> np.ndarray:
        return self.to_model(self.cache_text(texts))


def _normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _load_reducer_callable(path: Path, expect_id: Optional[str] = None) -> Callable[[np.ndarray], np.ndarray]:
    """``x (N, L) -> normalize(x U) (N, L')`` of a reducer file written by ``langocc fit-reducer``."""
    from langocc.reducer import Reducer

    reducer = Reducer.load(path)
    if expect_id is not None and reducer.reducer_id != expect_id:
        raise DataError(f"{path}: reducer {reducer.reducer_id}, but {expect_id} is needed here")
    return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)


def checkpoint_reducer(state: dict) -> Optional[Callable[[np.ndarray], np.ndarray]]:
    """The reducer the trainer applied on the fly, or None.

    ``state["reducer"]`` is the reducer's JSON plus its ``U`` (written by the trainer), or ``{"path", ...}``.
    """
    info = state.get("reducer")
    if not info:
        return None
    from langocc.reducer import Reducer

    if isinstance(info, dict) and info.get("U") is not None:
        U = info["U"]
        U = U.detach().cpu().numpy() if hasattr(U, "detach") else np.asarray(U)
        reducer = Reducer(U=U.astype(np.float32), teacher_id=str(info.get("teacher_id", "")),
                          vocabulary_hash=str(info.get("vocabulary_hash", "")))
        if info.get("reducer_id") and reducer.reducer_id != info["reducer_id"]:
            raise DataError(f"checkpoint reducer U does not match its id {info['reducer_id']} (checkpoint modified?)")
        return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)
    path = Path(info["path"]) if isinstance(info, dict) else Path(info)
    rid = info.get("reducer_id") if isinstance(info, dict) else None
    if not path.is_file():
        raise DataError(f"the checkpoint was trained with the reducer {path}, which is missing")
    return _load_reducer_callable(path, rid)


def _cache_reducer(cache, reducer_path: Optional[Path]) -> Callable[[np.ndarray], np.ndarray]:
    """The reducer a reduced cache was written with (needed to embed free text into the cache's space): the copy
    in the cache folder (:func:`langocc.pipeline.text_embed.cache_reducer`), or ``reducer_path``."""
    if reducer_path is not None:
        return _load_reducer_callable(Path(reducer_path), cache.meta.reducer_id)
    from langocc.pipeline.text_embed import cache_reducer

    reducer = cache_reducer(cache)
    return lambda x: np.asarray(reducer.reduce(np.asarray(x, dtype=np.float32)), dtype=np.float32)
