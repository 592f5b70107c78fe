"""The learning-rate schedule of train.py: warmup, a constant phase, then cosine decay over decay_iters."""
import math

import pytest

import train


@pytest.fixture
def schedule(monkeypatch):
    def set_(**kw):
        for k, v in {"learning_rate": 2e-3, "min_lr": 1e-4, "warmup_iters": 200, **kw}.items():
            monkeypatch.setattr(train, k, v)
        return train.lr_at
    return set_


def test_decay_iters_zero_is_plain_cosine_after_the_warmup(schedule):
    lr = schedule(max_iters=5000, decay_iters=0)
    for it in (200, 1000, 2600, 4999):
        frac = (it - 200) / 4800
        assert lr(it) == pytest.approx(1e-4 + 0.5 * (1 + math.cos(math.pi * frac)) * 1.9e-3)


def test_warmup_stable_decay_holds_the_rate_then_decays_to_min_lr(schedule):
    lr = schedule(max_iters=3600, decay_iters=1000)
    assert lr(0) == pytest.approx(2e-3 / 200) and lr(199) == pytest.approx(2e-3)
    assert all(lr(it) == pytest.approx(2e-3) for it in (200, 1500, 2600))          # stable until the decay
    decay = [lr(it) for it in range(2600, 3601, 50)]
    assert all(a > b for a, b in zip(decay, decay[1:]))                           # then strictly falling
    assert lr(3100) == pytest.approx((2e-3 + 1e-4) / 2) and lr(3600) == pytest.approx(1e-4)
