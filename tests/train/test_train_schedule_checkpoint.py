"""LR schedule endpoints and the checkpoint files (atomic writes, pruning, bad files)."""
import math

import pytest
import torch

from langocc.errors import DataError
from langocc.pipeline.formats import checkpoint as ckpt
from langocc.pipeline.formats.checkpoint import atomic_link, latest_checkpoint, load_checkpoint, save_checkpoint
from langocc.pipeline.train.schedule import lr_at, make_scheduler


def test_warmup_hold_cosine():
    kw = dict(lr=1.0, min_lr=0.1, warmup_steps=4, total_steps=20, hold_steps=6)
    assert [lr_at(s, **kw) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert all(lr_at(s, **kw) == 1.0 for s in range(4, 10))
    assert lr_at(15, **kw) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_at(20, **kw) == pytest.approx(0.1) and lr_at(500, **kw) == pytest.approx(0.1)
    vals = [lr_at(s, **kw) for s in range(10, 21)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_scheduler_drives_the_optimizer():
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=2.0)
    sch = make_scheduler(opt, lr=2.0, min_lr=0.0, warmup_steps=2, total_steps=4)
    seen = []
    for _ in range(4):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sch.step()
    assert seen == pytest.approx([1.0, 2.0, 2.0, 1.0])


def test_checkpoints_are_atomic_pruned_and_validated(tmp_path):
    for step in (1, 2, 3, 4):
        save_checkpoint({"step": step, "model": {"w": torch.ones(2) * step}}, tmp_path, keep=2)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["last.pt", "step_0000003.pt", "step_0000004.pt"]  # no .tmp-* leftovers, 2 kept
    assert load_checkpoint(latest_checkpoint(tmp_path))["step"] == 4
    bad = tmp_path / "trunc.pt"
    bad.write_bytes((tmp_path / "checkpoints" / "last.pt").read_bytes()[:100])
    with pytest.raises(DataError, match="trunc.pt"):
        load_checkpoint(bad)
    torch.save({"step": 1}, tmp_path / "foreign.pt")
    with pytest.raises(DataError, match="not a langocc checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(DataError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    assert latest_checkpoint(tmp_path / "empty") is None


def test_last_and_final_name_the_step_file_once(tmp_path, monkeypatch):
    save_checkpoint({"step": 5, "model": {"w": torch.ones(3)}}, tmp_path, keep=2)
    ckdir = tmp_path / "checkpoints"
    assert (ckdir / "last.pt").samefile(ckdir / "step_0000005.pt")  # serialised once, not twice
    atomic_link(ckdir / "last.pt", tmp_path / "checkpoint.pt")
    assert (tmp_path / "checkpoint.pt").samefile(ckdir / "step_0000005.pt")
    save_checkpoint({"step": 6, "model": {"w": torch.zeros(3)}}, tmp_path, keep=1)  # prunes step 5
    assert sorted(p.name for p in ckdir.iterdir()) == ["last.pt", "step_0000006.pt"]
    assert load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 5  # the final file outlives the pruned step file
    assert load_checkpoint(ckdir / "last.pt")["step"] == 6

    def no_links(src, dst):
        raise OSError("hard links not supported")

    monkeypatch.setattr(ckpt.os, "link", no_links)
    atomic_link(ckdir / "last.pt", tmp_path / "copied.pt")  # falls back to a copy
    assert not (tmp_path / "copied.pt").samefile(ckdir / "last.pt")
    assert load_checkpoint(tmp_path / "copied.pt")["step"] == 6
    assert not any(".tmp-" in p.name for p in tmp_path.iterdir())
