"""Real-time chunking by hard in-painting, and the latency protocol of the policy wrapper."""
import math
import os
import sys

import pytest
import torch
from hypothesis import given, settings, strategies as st

from conftest import ROOT, batch_loss, decode, grounded, grounding_of, make_model, make_obs, prefix_of
from policy import TBDPolicy
from tbd_variants import in_paint_prefix
from tbd_vla import normalize, to_bins


@torch.no_grad()
def test_frozen_tokens_come_back_exactly_and_are_never_repredicted(model, obs):
    D_a = model.cfg.D_a
    frozen = torch.randint(0, model.cfg.N_b, (3, 3 * D_a))
    out = decode(model, obs, horizon=12, frozen=frozen)
    assert torch.equal(out["tokens"][:, :3 * D_a], frozen)
    centres = model.centres[frozen].view(3, 3, D_a)
    expect = (centres + 1) / 2 * (model.action_hi - model.action_lo) + model.action_lo
    torch.testing.assert_close(out["actions"][:, :3], expect)


@torch.no_grad()
@pytest.mark.parametrize("use_cache", [True, False])
def test_the_free_tokens_of_a_partly_frozen_block_see_the_frozen_ones_as_bins_not_mask(use_cache):
    """Oracle: the first pass's logits, rebuilt by hand through the training layout: [prefix | anchor |
    noisy block 0 holding the 3 frozen timesteps' bin tokens and MASK for the last one]. Both decoding
    paths (cached, recomputed) must give them; MASK in place of the frozen bins gives other logits."""
    model = make_model(goal_query=False, goal_offset=False, ground_colours=())     # no grounding pass
    obs = make_obs(model.cfg, n=2)
    B = model.B
    tok = model.tok
    frozen = torch.randint(0, model.cfg.N_b, (2, 3 * model.cfg.D_a))           # 6 of block 0's 8 tokens
    out = decode(model, obs, horizon=4, n_d=2, frozen=frozen, use_cache=use_cache)
    noisy = torch.full((2, B), tok.MASK)
    noisy[:, :6] = frozen + tok.bin0
    anchor = torch.full((2, B), tok.MASK)
    idx = list(range(model.P)) + model.slot(0) + model.slot(0, noisy=True)

    def first_pass(block):
        x = torch.cat([prefix_of(model, obs), model.embed(anchor), model.embed(block)], 1)
        return model.bin_logits(model.forward(x, idx)[:, -B:])
    torch.testing.assert_close(out["trace"][0]["logits"], first_pass(noisy), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(first_pass(torch.full((2, B), tok.MASK)), first_pass(noisy), atol=1e-3)
    assert out["passes"] == 2 and torch.equal(out["tokens"][:, :6], frozen)


@torch.no_grad()
def test_a_fully_frozen_block_costs_no_pass(model, obs):
    m, D_a, n_d = model.cfg.m, model.cfg.D_a, model.cfg.n_d
    for frozen_steps, free_blocks in ((m, 2), (m + 1, 2), (2 * m, 1)):
        frozen = torch.randint(0, model.cfg.N_b, (3, frozen_steps * D_a))
        out = decode(model, obs, horizon=12, frozen=frozen)
        assert out["passes"] == (3 - frozen_steps // m) * n_d, (frozen_steps, out["passes"])


@torch.no_grad()
def test_in_painted_context_changes_the_free_tokens_distribution(model, obs):
    # the free block's first pass reads the frozen block as context (an untrained model's argmax may not move)
    a = decode(model, obs, horizon=8, frozen=torch.zeros(3, 8, dtype=torch.long))
    b = decode(model, obs, horizon=8, frozen=torch.full((3, 8), model.cfg.N_b - 1))
    assert [t["block"] for t in a["trace"]] == [1] * model.cfg.n_d          # block 0 is frozen: no pass
    assert not torch.allclose(a["trace"][0]["logits"], b["trace"][0]["logits"], atol=1e-3)


class Recorder:
    """Wraps a model and records each decode_chunk call."""

    def __init__(self, model):
        self.model, self.cfg, self.calls = model, model.cfg, []

    def __getattr__(self, name):                      # action_lo, action_hi, ...: the wrapped model's
        return getattr(self.model, name)

    def decode_chunk(self, images, state, tasks, **kw):
        out = self.model.decode_chunk(images, state, tasks, **kw)
        self.calls.append({"state": state, "out": out, **kw})
        return out


def run_policy(model, steps, **kw):
    rec = Recorder(model)
    policy = TBDPolicy(rec, grounding_of(model), **kw)
    obs_seq = [make_obs(model.cfg, n=2, seed=t) for t in range(steps)]
    actions = [policy.select_action(o) for o in obs_seq]
    return rec, obs_seq, actions


@pytest.mark.parametrize("freeze", ["executed", "tokens"])
def test_first_chunk_is_synchronous_then_rtc_freezes_the_executed_tail(freeze):
    model = make_model()
    model.set_stats([-2.0] * 4, [2.0] * 4, [-0.5, -0.2], [0.5, 0.3])
    H_a, L = 8, 3
    rec, obs_seq, actions = run_policy(model, 2 * H_a + 1, H_a=H_a, latency=L, rtc="rtc", freeze=freeze)
    first, second, third = rec.calls
    assert first["frozen"] is None and first["horizon"] == H_a
    assert first["state"] is obs_seq[0]["observation.state"]
    assert second["state"] is obs_seq[H_a - L]["observation.state"]   # planned L steps before it takes over
    D_a = model.cfg.D_a

    def frozen_for(call, t0, env_steps):    # what stands for chunk timesteps t0..t0+L-1, run at env_steps
        if freeze == "tokens":
            return call["out"]["tokens"][:, t0 * D_a: (t0 + L) * D_a]
        executed = torch.stack([actions[t] for t in env_steps], 1)                 # [N, L, D_a]
        return to_bins(normalize(executed, model.action_lo, model.action_hi), model.cfg.N_b).flatten(1)

    torch.testing.assert_close(second["frozen"], frozen_for(first, H_a - L, range(H_a - L, H_a)))
    assert second["horizon"] == L + H_a
    for i in range(H_a):                                              # executed from index L
        torch.testing.assert_close(actions[H_a + i], second["out"]["actions"][:, L + i])
    # later chunks freeze from the previous chunk's executed window [L, L + H_a)
    torch.testing.assert_close(third["frozen"], frozen_for(second, H_a, range(2 * H_a - L, 2 * H_a)))


def test_freezing_the_executed_value_differs_from_freezing_the_argmax_token():
    """Expectation decoding executes sum_x p(x) c(x), which need not lie in the argmax bin: freeze='executed'
    in-paints what the robot did, freeze='tokens' what the previous chunk's argmax said."""
    model = make_model()
    rec_e, _, _ = run_policy(model, 9, H_a=8, latency=2, rtc="rtc", freeze="executed")
    rec_t, _, _ = run_policy(model, 9, H_a=8, latency=2, rtc="rtc", freeze="tokens")
    assert not torch.equal(rec_e.calls[1]["frozen"], rec_t.calls[1]["frozen"])


def test_naive_async_executes_from_L_without_in_painting_and_none_from_zero():
    model = make_model()
    rec, _, actions = run_policy(model, 9, H_a=8, latency=2, rtc="naive")
    assert rec.calls[1]["frozen"] is None
    torch.testing.assert_close(actions[8], rec.calls[1]["out"]["actions"][:, 2])
    rec, obs_seq, actions = run_policy(model, 9, H_a=8, latency=2, rtc="none")
    assert rec.calls[1]["frozen"] is None and rec.calls[1]["state"] is obs_seq[6]["observation.state"]
    torch.testing.assert_close(actions[8], rec.calls[1]["out"]["actions"][:, 0])


def test_policy_queue_replans_every_H_a_steps_and_reset_clears_it():
    model = make_model()
    rec = Recorder(model)
    policy = TBDPolicy(rec, grounding_of(model), H_a=5)
    for t in range(11):
        policy.select_action(make_obs(model.cfg, n=1, seed=t))
    assert len(rec.calls) == math.ceil(11 / 5)
    policy.reset()
    policy.select_action(make_obs(model.cfg, n=1))
    assert len(rec.calls) == 4 and rec.calls[-1]["frozen"] is None


def test_single_observation_gives_a_single_action(model):
    o = make_obs(model.cfg, n=1)
    single = {"observation.image": o["observation.image"][0], "observation.state": o["observation.state"][0],
              "task": o["task"][0]}
    assert TBDPolicy(*grounded(model)).select_action(single).shape == (model.cfg.D_a,)


@pytest.mark.parametrize("kw",
                         [dict(H_a=14, latency=4), dict(latency=9), dict(rtc="sometimes"),
                          dict(freeze="argmax")])
def test_impossible_latency_settings_are_refused(model, kw):
    with pytest.raises(ValueError):
        TBDPolicy(*grounded(model), **kw)


@settings(max_examples=40)
@given(st.integers(1, 4), st.integers(1, 8), st.data())
def test_training_time_rtc_gives_the_prefix_and_fully_masks_the_rest_of_its_block(K, B, data):
    N = 6
    masked = torch.rand(N, K * B,
                        generator=torch.Generator().manual_seed(data.draw(st.integers(0, 99)))) < 0.5
    n = torch.tensor(data.draw(st.lists(st.integers(0, K * B), min_size=N, max_size=N)))
    out = in_paint_prefix(masked, n, B)
    for i in range(N):
        j = torch.arange(K * B)
        if n[i] == 0:
            assert torch.equal(out[i], masked[i]); continue
        assert not out[i, : n[i]].any()                                    # given: never masked, no loss
        boundary = (j >= n[i]) & (j // B == n[i] // B)
        # the rest of its block starts from [MASK]
        assert out[i, boundary].all()
        later = j // B > n[i] // B
        # later blocks follow the usual rule
        assert torch.equal(out[i, later], masked[i, later])


def test_the_loss_never_counts_a_given_prefix(model, obs):
    """Changing the labels of the given prefix moves the loss only through the context, never as a target:
    with every block after the prefix given too, nothing is left to predict and the loss is 0."""
    c = model.cfg
    action = torch.rand(3, c.H_p, c.D_a, generator=torch.Generator().manual_seed(0)) * 2 - 1
    batch = {**obs, "action": action, "ground.goal": torch.zeros(3, 2),
             "action.prefix_steps": torch.full((3,), c.H_p)}
    assert batch_loss(model, batch)["action_loss"].item() == 0.0
    batch["action.prefix_steps"] = torch.tensor([1, 4, 7])
    assert batch_loss(model, batch)["action_loss"].item() > 0.0


def test_latency_gif_shows_rtc_replans_retracing_the_executed_path(tmp_path):
    """docs/figures.py's latency GIF: under RTC a re-plan's first L timesteps are the executed actions
    in-painted as their bins, so the drawn prefix retraces the path walked to within L half-bins (a prefix
    drawn from the wrong anchor, or actions not frozen, would stray by whole steps)."""
    sys.path.insert(0, os.path.join(ROOT, "docs"))
    import figures
    from PIL import Image
    from conftest import grounding_of
    from tbd_checkpoint import save_checkpoint
    model = make_model(N_b=64)
    c = model.cfg            # slow actions, so that no step is cut by the speed limit or the arena's walls
    model.set_stats([-1.0] * c.D_s, [1.0] * c.D_s, [-0.02] * c.D_a, [0.02] * c.D_a)
    save_checkpoint(tmp_path / "ckpt.pt", model, grounding_of(model))
    gaps = figures.draw_latency_gif(tmp_path / "ckpt.pt", tmp_path / "lat.gif", [0], latency=2,
                                    world="reach2d")
    gif = Image.open(tmp_path / "lat.gif")
    assert gif.size[0] == 2 * gif.size[1] + 4 and gif.n_frames > 8          # two panels, one frame a step
    bin_width = max(h - l for l, h in zip(model.action_lo.tolist(), model.action_hi.tolist())) / model.cfg.N_b
    assert 0 < gaps["rtc"] <= 2 * bin_width / 2 + 1e-6, gaps                # latency 2: two half-bins
