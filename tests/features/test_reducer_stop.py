"""The reducer's early-stopping rules (``fit_reducer(stop_rule=...)``, ``langocc fit-reducer --stop-rule``)."""
import numpy as np
import pytest
import torch

from langocc.reducer import EarlyStop, fit_reducer, reducer_loss, stop_epoch

# three epochs of descent, then a loss that creeps up by 1e-5 per epoch
CREEP = [5.0, 4.0, 3.0] + [2.0 + 1e-5 * k for k in range(40)]
# a slow descent of 5e-5 per epoch: below the authors' 1e-4, above our 1e-6
SLOW = [1.0 - 5e-5 * k for k in range(100)]


def test_authors_rule_stops_after_31_epochs_with_small_changes():
    # epoch 3 changes the loss by 1 (counter 0); epochs 4.. change it by 1e-5: the counter reaches 31 at epoch 34
    assert stop_epoch(CREEP, "authors") == (34, "plateau")
    assert stop_epoch(SLOW, "authors") == (31, "plateau")  # the first epoch counts against L_-1 = 1e4: 0
    # a change of 1e-4 or more resets the counter
    base = [2.0 + 1e-5 * k for k in range(80)]
    jumpy = base[:20] + [base[19] + 2e-4] + base[20:]
    assert stop_epoch(jumpy, "authors") == (52, "plateau")


def test_best_rule_stops_after_30_epochs_without_improvement():
    assert stop_epoch(CREEP, "best") == (33, "plateau")
    assert stop_epoch(SLOW, "best") == (99, "epochs")


def test_both_stop_below_min_loss_and_an_unknown_rule_is_refused():
    for rule in ("authors", "best"):
        assert stop_epoch([1.0, 0.5, 5e-5, 1e-6], rule) == (2, "min_loss")
    with pytest.raises(ValueError, match="unknown stop rule"):
        EarlyStop("patience")


def test_fit_follows_its_rule_and_takes_the_step_of_the_last_epoch():
    t = np.random.default_rng(0).normal(size=(20, 16)).astype(np.float32)
    # lr 1e-6: every epoch changes the loss by far less than 1e-4, so the authors' rule stops at epoch 31
    a = fit_reducer(t, 8, epochs=3000, lr=1e-6, stop_rule="authors")
    assert (len(a.losses), a.stop_reason) == (32, "plateau") and stop_epoch(a.losses) == (31, "plateau")
    # the U returned is the one after epoch 31's step: the same as 32 epochs run without a stop (delta 0)
    assert torch.equal(a.U, fit_reducer(t, 8, epochs=32, lr=1e-6, stop_rule="authors", delta=0.0).U)
    b = fit_reducer(t, 8, epochs=3000, lr=0.05, stop_rule="best")
    assert b.stop_reason == "plateau" and stop_epoch(b.losses, "best") == (len(b.losses) - 1, "plateau")
    tn = torch.nn.functional.normalize(torch.from_numpy(t), dim=-1)
    assert float(reducer_loss(tn, b.U)) == pytest.approx(b.losses[-1], rel=1e-6)  # best: U of the last loss


def test_unclamped_arccos_can_end_the_fit_with_nan_and_the_last_finite_u_is_kept():
    t = np.random.default_rng(0).normal(size=(20, 16)).astype(np.float32)
    a = fit_reducer(t, 16, epochs=3000, lr=3e-4, stop_rule="authors")  # a prompt reconstructed exactly: cos = 1
    assert a.stop_reason == "nan" and bool(torch.isfinite(a.U).all()) and np.isfinite(a.losses).all()
    c = fit_reducer(t, 16, epochs=len(a.losses) + 50, lr=3e-4, stop_rule="authors", clamp_cosine=True)
    assert c.stop_reason != "nan"


def test_the_authors_arccos_is_not_clamped():
    t = torch.nn.functional.normalize(torch.randn(4, 6, generator=torch.Generator().manual_seed(0)), dim=-1)
    U = torch.eye(6)  # exact reconstruction: cos = 1 up to rounding
    clamped, raw = float(reducer_loss(t, U, clamp=True)), float(reducer_loss(t, U, clamp=False))
    assert clamped == pytest.approx(10 * np.arccos(np.float32(1 - 1e-7)), rel=1e-3)
    assert np.isnan(raw) or raw < clamped
