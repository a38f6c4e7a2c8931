"""MaskCLIP teacher == an independent computation with open_clip's own modules (random weights), stride and dims."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from langocc.errors import DataError
from langocc.pipeline.teachers import build_teacher
from langocc.pipeline.teachers.base import TeacherView
from langocc.pipeline.teachers.maskclip import MaskCLIPConfig, load_clip, maskclip_dense, window_origins


@pytest.fixture(scope="module")
def teacher():
    return build_teacher("maskclip", input_size=(64, 96), seed=3)


def _reference(model, images: torch.Tensor, self_only: bool = True) -> torch.Tensor:
    """Independent MaskCLIP: open_clip's own blocks; the last block run by open_clip with an attention mask that
    lets every token attend only to itself (softmax over one key = 1, so attention output = its own value)."""
    visual = model.visual
    B, _, H, W = images.shape
    h, w = H // 16, W // 16
    x = visual.conv1(images)  # (B, C, h, w)
    x = x.flatten(2).transpose(1, 2)
    x = torch.cat([visual.class_embedding.expand(B, 1, -1), x], 1)
    pos = visual.positional_embedding
    grid = pos[1:].reshape(1, 14, 14, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)
    x = x + torch.cat([pos[:1], grid.permute(0, 2, 3, 1).reshape(h * w, -1)], 0)
    x = visual.ln_pre(x)
    for blk in visual.transformer.resblocks[:-1]:
        x = blk(x)
    n = x.shape[1]
    only_self = torch.full((n, n), float("-inf"))
    only_self.fill_diagonal_(0.0)
    x = visual.transformer.resblocks[-1](x, attn_mask=only_self if self_only else None)
    x = visual.ln_post(x)[:, 1:] @ visual.proj
    return F.normalize(x, dim=-1).reshape(B, h, w, -1)


def test_equals_independent_computation(teacher):
    rng = np.random.default_rng(0)
    views = [TeacherView(rng.integers(0, 255, (90, 160, 3), dtype=np.uint8), key=f"v{i}") for i in range(2)]
    ours = teacher.encode_images(views)
    prepared = torch.from_numpy(np.stack([teacher.prepare(v) for v in views]))
    with torch.no_grad():
        ref = _reference(teacher.model, prepared).numpy()
    assert ours.shape == (2, 4, 6, 512)  # 64x96 input, stride 16, L = 512
    assert np.abs(ours - ref).max() < 1e-4
    assert np.allclose(np.linalg.norm(ours, axis=-1), 1.0, atol=1e-5)
    assert teacher.map_size((900, 1600)) == (4, 6)
    assert teacher.feature_dim == 512 and "random" in teacher.teacher_id
    with torch.no_grad():  # the q-k attention really is dropped: the ordinary last block gives other features
        full = _reference(teacher.model, prepared, self_only=False).numpy()
    assert np.abs(ours - full).max() > 1e-2


def test_sliding_windows_cover_the_image(teacher, monkeypatch):
    assert window_origins(100, 64, 32) == [0, 32, 36]
    assert window_origins(64, 64, 32) == [0]
    monkeypatch.setattr(teacher.config, "window", 64)  # 64x96 input: windows at x = 0 and 32
    monkeypatch.setattr(teacher.config, "window_stride", 32)
    rng = np.random.default_rng(2)
    x = teacher.prepare(TeacherView(rng.integers(0, 255, (64, 96, 3), dtype=np.uint8), "w"))
    f = teacher.forward([x])
    assert f.shape == (1, 4, 6, 512)
    assert np.allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)
    with torch.no_grad():
        left = maskclip_dense(teacher.model.visual, torch.from_numpy(x[None, :, :, :64])).numpy()
        right = maskclip_dense(teacher.model.visual, torch.from_numpy(x[None, :, :, 32:])).numpy()
    # columns 0-1 are seen by the left window only, 4-5 by the right one, 2-3 by both (mean, renormalised)
    assert np.abs(f[:, :, :2] - left[:, :, :2]).max() < 1e-4
    assert np.abs(f[:, :, 4:] - right[:, :, 2:]).max() < 1e-4
    both = left[:, :, 2:4] + right[:, :, :2]
    assert np.abs(f[:, :, 2:4] - both / np.linalg.norm(both, axis=-1, keepdims=True)).max() < 1e-4


def test_text_encoder_averages_templates(teacher, monkeypatch):
    assert len(teacher.templates) == 85
    monkeypatch.setattr(teacher, "_templates", teacher.templates[:5])  # 5 of the 85: same code, faster
    raw = teacher.encode_text_raw([tpl.format("car") for tpl in teacher.templates])
    mean = raw.mean(0)
    expected = mean / np.linalg.norm(mean)
    got = teacher.encode_text(["car"])[0]
    assert np.allclose(got, expected, atol=1e-5)


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    """Loading a local checkpoint (ViT-S-16 here: same code path, 4x smaller files than ViT-B-16)."""
    model, _ = load_clip(MaskCLIPConfig(model_name="ViT-S-16", seed=5))
    path = tmp_path / "clip.pt"
    torch.save(model.state_dict(), path)
    loaded, tag = load_clip(MaskCLIPConfig(model_name="ViT-S-16", checkpoint=str(path), seed=99))
    assert tag.startswith("sha-")
    for a, b in zip(loaded.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a, b)
    sd = dict(model.state_dict())
    sd["visual.proj"] = torch.zeros(sd["visual.proj"].shape[0], 7)  # another output dim
    bad = tmp_path / "other-proj.pt"
    torch.save(sd, bad)
    with pytest.raises(DataError, match="does not fit ViT-S-16"):
        load_clip(MaskCLIPConfig(model_name="ViT-S-16", checkpoint=str(bad)))
    del sd["visual.proj"]
    torch.save(sd, bad)
    with pytest.raises(DataError, match="1 missing keys"):
        load_clip(MaskCLIPConfig(model_name="ViT-S-16", checkpoint=str(bad)))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="not a readable checkpoint"):
        load_clip(MaskCLIPConfig(checkpoint=str(junk)))
