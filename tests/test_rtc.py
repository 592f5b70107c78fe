"""Real-time chunking by hard in-painting, and the latency protocol of the policy wrapper (NOTES, 'RTC')."""
import math

import pytest
import torch

from conftest import make_model, make_obs
from tbd_vla import TBDPolicy


@torch.no_grad()
def test_frozen_tokens_come_back_exactly_and_are_never_repredicted(model, obs):
    D_a = model.cfg.D_a
    frozen = torch.randint(0, model.cfg.N_b, (3, 3 * D_a))
    out = model.predict_action_chunk(obs, horizon=12, frozen=frozen)
    assert torch.equal(out["tokens"][:, :3 * D_a], frozen)
    centres = model.centres[frozen].view(3, 3, D_a)
    expect = (centres + 1) / 2 * (model.action_hi - model.action_lo) + model.action_lo
    torch.testing.assert_close(out["actions"][:, :3], expect)


@torch.no_grad()
def test_a_fully_frozen_block_costs_no_pass(model, obs):
    m, D_a, n_d = model.cfg.m, model.cfg.D_a, model.cfg.n_d
    for frozen_steps, free_blocks in ((m, 2), (m + 1, 2), (2 * m, 1)):
        frozen = torch.randint(0, model.cfg.N_b, (3, frozen_steps * D_a))
        out = model.predict_action_chunk(obs, horizon=12, frozen=frozen)
        assert out["passes"] == (3 - frozen_steps // m) * n_d, (frozen_steps, out["passes"])


@torch.no_grad()
def test_in_painted_context_changes_the_free_tokens(model, obs):
    a = model.predict_action_chunk(obs, horizon=8, frozen=torch.zeros(3, 8, dtype=torch.long))
    b = model.predict_action_chunk(obs, horizon=8, frozen=torch.full((3, 8), model.cfg.N_b - 1))
    assert not torch.equal(a["tokens"][:, 8:], b["tokens"][:, 8:])


class Recorder:
    """Wraps a model and records each predict_action_chunk call."""

    def __init__(self, model):
        self.model, self.cfg, self.calls = model, model.cfg, []

    def predict_action_chunk(self, obs, **kw):
        out = self.model.predict_action_chunk(obs, **kw)
        self.calls.append({"obs": obs, "out": out, **kw})
        return out


def run_policy(model, steps, **kw):
    rec = Recorder(model)
    policy = TBDPolicy(rec, **kw)
    obs_seq = [make_obs(model.cfg, n=2, seed=t) for t in range(steps)]
    actions = [policy.select_action(o) for o in obs_seq]
    return rec, obs_seq, actions


def test_first_chunk_is_synchronous_then_rtc_freezes_the_executed_tail():
    model = make_model()
    H_a, L = 8, 3
    rec, obs_seq, actions = run_policy(model, 2 * H_a + 1, H_a=H_a, latency=L, rtc="rtc")
    first, second, third = rec.calls
    assert first["frozen"] is None and first["obs"] is obs_seq[0] and first["horizon"] == H_a
    assert second["obs"] is obs_seq[H_a - L]                          # the stale observation
    D_a = model.cfg.D_a
    torch.testing.assert_close(second["frozen"], first["out"]["tokens"][:, (H_a - L) * D_a: H_a * D_a])
    assert second["horizon"] == L + H_a
    for i in range(H_a):                                              # executed from index L
        torch.testing.assert_close(actions[H_a + i], second["out"]["actions"][:, L + i])
    # later chunks freeze from the previous chunk's executed window [L, L + H_a)
    torch.testing.assert_close(third["frozen"], second["out"]["tokens"][:, H_a * D_a: (H_a + L) * D_a])


def test_naive_async_executes_from_L_without_in_painting_and_none_from_zero():
    model = make_model()
    rec, _, actions = run_policy(model, 9, H_a=8, latency=2, rtc="naive")
    assert rec.calls[1]["frozen"] is None
    torch.testing.assert_close(actions[8], rec.calls[1]["out"]["actions"][:, 2])
    rec, obs_seq, actions = run_policy(model, 9, H_a=8, latency=2, rtc="none")
    assert rec.calls[1]["frozen"] is None and rec.calls[1]["obs"] is obs_seq[6]
    torch.testing.assert_close(actions[8], rec.calls[1]["out"]["actions"][:, 0])


def test_policy_queue_replans_every_H_a_steps_and_reset_clears_it():
    model = make_model()
    rec = Recorder(model)
    policy = TBDPolicy(rec, H_a=5)
    for t in range(11):
        policy.select_action(make_obs(model.cfg, n=1, seed=t))
    assert len(rec.calls) == math.ceil(11 / 5)
    policy.reset()
    policy.select_action(make_obs(model.cfg, n=1))
    assert len(rec.calls) == 4 and rec.calls[-1]["frozen"] is None


def test_single_observation_gives_a_single_action(model):
    o = make_obs(model.cfg, n=1)
    single = {"observation.image": o["observation.image"][0], "observation.state": o["observation.state"][0], "task": o["task"][0]}
    assert TBDPolicy(model).select_action(single).shape == (model.cfg.D_a,)


@pytest.mark.parametrize("kw", [dict(H_a=14, latency=4), dict(latency=9), dict(rtc="sometimes")])
def test_impossible_latency_settings_are_refused(model, kw):
    with pytest.raises(ValueError):
        TBDPolicy(model, **kw)
