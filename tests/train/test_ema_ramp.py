"""The EMA decay ramps (``train.ema_ramp``): the authors' (paper preset) and the warm-up one."""
import math

import pytest
import torch

from langocc.config import load_config
from langocc.errors import ConfigError
from langocc.pipeline.train.checks import check_train_config
from langocc.pipeline.train.ema import EMA, ema_decay_at


@pytest.mark.parametrize("n", [0, 1000, 10000])
def test_authors_ramp_is_bevdepths_formula_started_at_10560(n):
    expected = 0.999 * (1 - math.exp(-(10560 + n) / 2000))
    assert ema_decay_at(n, 0.999, "authors") == pytest.approx(expected, rel=1e-14)
    assert ema_decay_at(n, 0.999, "authors") == pytest.approx({0: 0.993913, 1000: 0.995914, 10000: 0.998966}[n],
                                                              abs=1e-6)


@pytest.mark.parametrize("n", [0, 1000, 10000])
def test_warmup_ramp(n):
    assert ema_decay_at(n, 0.999, "warmup") == min(0.999, (1 + n) / (10 + n))


def test_the_first_update_uses_n_1_and_the_ramp_is_checkpointed():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    ema = EMA(model, 0.999, "authors")
    before = ema.state["weight"].clone()
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)
    d = 0.999 * (1 - math.exp(-10561 / 2000))
    assert torch.allclose(ema.state["weight"], d * before + (1 - d) * model.weight)
    other = EMA(model, 0.5)
    other.load_state_dict(ema.state_dict())
    assert (other.ramp, other.updates, other.decay) == ("authors", 1, 0.999)


def test_paper_preset_uses_the_authors_ramp_and_a_bad_ramp_names_its_key():
    cfg = load_config("paper")
    assert cfg.train.ema and cfg.train.ema_ramp == "authors" and cfg.train.ema_decay == 0.999
    assert load_config("tiny").train.ema_ramp == "warmup"
    cfg.train.ema_ramp = "linear"
    with pytest.raises(ConfigError, match="train.ema_ramp"):
        check_train_config(cfg)
    with pytest.raises(ValueError, match="unknown EMA ramp"):
        EMA(torch.nn.Linear(1, 1), 0.9, "linear")
