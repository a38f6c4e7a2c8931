"""The reducer: formulas, fit quality on the vocabulary, save/load, reduced caches and text queries."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from fixtures.cache import TINY_CACHE_IMAGE_SIZE, TINY_ORACLE_OPTIONS

from langocc.cli.main import cli
from langocc.errors import ConfigError, DataError
from langocc.pipeline.extract_features import ExtractConfig, run_extraction
from langocc.pipeline.feature_cache import FeatureCache
from langocc.pipeline.text_embed import embed_texts
from langocc.reducer import Reducer, fit_reducer, reconstruct, reduce, reducer_loss


def test_formulas():
    torch.manual_seed(0)
    t = torch.nn.functional.normalize(torch.randn(5, 12), dim=-1)
    U = torch.randn(12, 4)
    tr = reduce(t, U)
    assert torch.allclose(tr, (t @ U) / (t @ U).norm(dim=-1, keepdim=True))
    rec = reconstruct(tr, U)
    assert torch.allclose(rec, (tr @ U.T) / (tr @ U.T).norm(dim=-1, keepdim=True))
    expected = 10 * torch.arccos((t * rec).sum(-1)).mean()
    assert torch.allclose(reducer_loss(t, U), expected, atol=1e-5)
    Q, _ = torch.linalg.qr(torch.randn(12, 12))
    assert reducer_loss(t, Q).item() < 0.01  # full-rank orthogonal U reconstructs exactly


@pytest.fixture(scope="module")
def fitted(tiny_cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("reducer") / "r128.pt"
    result = CliRunner().invoke(cli, ["fit-reducer", "--cache", tiny_cache_dir, "--dim", "128", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_l128_reconstructs_the_vocabulary(fitted, tiny_cache_dir):
    r = Reducer.load(fitted)
    te = FeatureCache(tiny_cache_dir).text_embeddings()
    cos = (r.reconstruct(r.reduce(te.embeddings)) * te.embeddings).sum(1)
    assert r.L == 384 and r.dim == 128 and r.teacher_id == FeatureCache(tiny_cache_dir).meta.teacher_id
    assert cos.mean() >= 0.95
    assert r.info["fit"]["epochs"] <= 251 and Path(str(fitted) + ".json").is_file()
    assert Path(str(fitted) + ".png").is_file()
    x = torch.from_numpy(te.embeddings[:3])
    assert torch.allclose(r.reduce(x), torch.from_numpy(r.reduce(te.embeddings[:3])), atol=1e-5)
    with pytest.raises(ConfigError, match="L=384"):
        r.reduce(np.zeros((2, 512), np.float32))


def test_fit_is_deterministic_and_stops_early():
    rng = np.random.default_rng(0)
    t = rng.normal(size=(20, 16)).astype(np.float32)
    a, b = fit_reducer(t, 16, epochs=50), fit_reducer(t, 16, epochs=50)
    assert torch.equal(a.U, b.U)
    assert fit_reducer(t, 16, epochs=5000, lr=0.05, stop_rule="best").stop_reason in ("min_loss", "plateau")
    # the authors' rule needs 31 epochs in a row within 1e-4: Adam at lr 0.05 keeps the loss moving by more
    assert fit_reducer(t, 16, epochs=400, lr=0.05).stop_reason == "epochs"


def test_reduced_cache_and_queries(fitted, tiny_mcap_dir, tiny_cache_dir, oracle_teacher, tmp_path):
    out = tmp_path / "reduced"
    report = run_extraction(ExtractConfig(mcap_dir=str(tiny_mcap_dir), out_dir=str(out), teacher="oracle",
                                          teacher_options=dict(TINY_ORACLE_OPTIONS), image_size=TINY_CACHE_IMAGE_SIZE,
                                          reducer=str(fitted)), teacher=oracle_teacher)
    assert report.manifest
    r = Reducer.load(fitted)
    cache, full = FeatureCache(out, verify=True), FeatureCache(tiny_cache_dir)
    assert cache.meta.feature_dim == 128 and cache.meta.reducer_id == r.reducer_id and cache.meta.teacher_dim == 384
    te = cache.text_embeddings()
    assert te.embeddings.shape == (76, 128)
    assert np.allclose(te.embeddings, r.reduce(full.text_embeddings().embeddings), atol=1e-5)
    cam_r = cache.load_scene(cache.scenes()[0]).keyframes[0].cameras[0]
    cam_f = full.load_scene(full.scenes()[0]).keyframes[0].cameras[0]
    assert cam_r.feature_map().shape[-1] == 128
    cos = (r.reduce(cam_f.feature_map()) * cam_r.feature_map()).sum(-1) / np.linalg.norm(cam_r.feature_map(), axis=-1)
    assert cos.min() > 0.999
    # queries land in the cache's space: a reduced cache reduces them
    q_full = embed_texts(["a metal pole"], cache_dir=tiny_cache_dir, teacher=oracle_teacher)
    q_red = embed_texts(["a metal pole"], cache_dir=out, teacher=oracle_teacher)
    assert q_full.shape == (1, 384) and q_red.shape == (1, 128)
    assert np.allclose(q_red, r.reduce(q_full), atol=1e-5)
    assert np.allclose(embed_texts(["sidewalk"], cache_dir=tiny_cache_dir, teacher=oracle_teacher)[0],
                       full.text_embeddings().embeddings[full.text_embeddings().prompts.index("sidewalk")], atol=1e-5)
    with pytest.raises(ConfigError, match="already reduced"):
        from langocc.pipeline.fit_reducer import FitReducerConfig, run_fit_reducer

        run_fit_reducer(FitReducerConfig(cache_dir=str(out), out=str(tmp_path / "x.pt")))


@pytest.mark.slow
def test_embed_text_cli(tiny_cache_dir, tmp_path):
    out = tmp_path / "q.npy"
    result = CliRunner().invoke(cli, ["embed-text", "--cache", tiny_cache_dir, "a metal pole", "a tree", "--out",
                                      str(out)])
    assert result.exit_code == 0, result.output
    q = np.load(out)
    assert q.shape == (2, 384) and np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    result = CliRunner().invoke(cli, ["embed-text", "--cache", str(tmp_path), "x"])
    assert result.exit_code == 2 and "manifest.json" in result.output


def test_tampered_reducer_is_refused(fitted, tmp_path):
    d = torch.load(fitted, weights_only=True)
    d["U"] = d["U"] * 2
    bad = tmp_path / "bad.pt"
    torch.save(d, bad)
    with pytest.raises(DataError, match="does not match its U"):
        Reducer.load(bad)


def test_save_creates_the_output_folder(tmp_path):
    U = np.linalg.qr(np.random.default_rng(0).normal(size=(8, 4)))[0]
    path = Reducer(U, teacher_id="oracle", vocabulary_hash="abc").save(tmp_path / "new" / "dir" / "r.pt")
    again = Reducer.load(path)
    assert np.allclose(again.U, U) and path.with_name("r.pt.json").is_file()
