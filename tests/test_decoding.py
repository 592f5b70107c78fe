"""Confidence-ordered denoising in n_d steps, decoding only the blocks needed (paper Sec. 4.3)."""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from conftest import decode, make_model, make_obs
from tbd_vla import commit_count, confidence_commit


@settings(max_examples=15)
@given(st.integers(1, 16), st.integers(1, 8), st.booleans())
def test_a_chunk_costs_ceil_Ha_over_m_times_n_d_transformer_passes_and_one_to_ground(H_a, n_d, use_cache):
    """The passes are counted by a spy on the transformer's forward, not read from the decoder's report:
    ceil(H_a / m) blocks of n_d passes, and the grounding part's one causal pass. Kills: a decoder that runs
    a pass twice (or an extra pass per block) while reporting len(trace)."""
    model = make_model()
    calls = []
    forward = model.forward
    model.forward = lambda *a, **kw: calls.append(1) or forward(*a, **kw)
    out = decode(model, make_obs(model.cfg, n=1), horizon=H_a, n_d=n_d, use_cache=use_cache)
    blocks = math.ceil(H_a / model.cfg.m)
    assert len(calls) == blocks * n_d + 1
    assert out["passes"] == blocks * n_d and out["grounding_passes"] == 1
    assert out["actions"].shape == (1, blocks * model.cfg.m, model.cfg.D_a)


@settings(max_examples=10)
@given(st.integers(1, 8), st.integers(0, 50))
def test_every_token_committed_once_and_never_changed(n_d, seed):
    model = make_model(seed % 2)
    out = decode(model, make_obs(model.cfg, n=2, seed=seed), horizon=16, n_d=n_d)
    trace = out["trace"]
    assert (out["tokens"] >= 0).all()
    prev = torch.full_like(out["tokens"], -1)
    for t in trace:
        was = prev >= 0
        assert torch.equal(t["tokens"][was], prev[was])           # committed tokens never change
        prev = t["tokens"]
    assert torch.equal(prev, out["tokens"])


@torch.no_grad()
def test_each_step_commits_the_most_confident_tokens(model, obs):
    out = decode(model, obs, horizon=16, n_d=3)
    trace = out["trace"]
    B = model.B
    for p, t in enumerate(trace):
        k, s = t["block"], t["step"]
        blk = slice(k * B, (k + 1) * B)
        before = trace[p - 1]["tokens"][:, blk] if s > 0 else torch.full_like(t["tokens"][:, blk], -1)
        newly = (before < 0) & (t["tokens"][:, blk] >= 0)
        still = t["tokens"][:, blk] < 0
        conf, best = t["logits"].softmax(-1).max(-1)
        assert torch.equal(t["tokens"][:, blk][newly], best[newly])   # committed to the argmax bin
        for i in range(conf.shape[0]):
            if still[i].any():
                assert conf[i][newly[i]].min() >= conf[i][still[i]].max()
        assert int(newly[0].sum()) == [3, 3, 2][s]           # B = 8 in 3 steps: ceil(8/3), ceil(5/2), 2


@torch.no_grad()
@pytest.mark.parametrize("m, D_a, n_d, counts", [(4, 2, 3, [3, 3, 2]), (4, 2, 5, [2, 2, 2, 1, 1]),
                                                  (4, 2, 8, [1] * 8), (3, 2, 4, [2, 2, 1, 1]),
                                                  (1, 3, 2, [2, 1]), (4, 2, 1, [8])])
def test_each_block_commits_by_the_hand_computed_schedule(m, D_a, n_d, counts):
    """Each step commits ceil(remaining / steps left), written out by hand for each (B = m * D_a, n_d)."""
    model = make_model(m=m, D_a=D_a, H_p=4 * m, H_a=4 * m, n_d=n_d)
    out = decode(model, make_obs(model.cfg, n=2), horizon=2 * m)
    committed = [int((t["tokens"][0] >= 0).sum()) for t in out["trace"]]
    steps = [b - a for a, b in zip([0] + committed, committed)]
    assert steps == counts * 2                                            # two blocks, the same schedule


def test_commit_schedule_is_ceil_remaining_over_steps_left():
    assert [commit_count(8, s) for s in (2, 1)] == [4, 8]
    assert commit_count(7, 3) == 3 and commit_count(1, 2) == 1


def test_confidence_commit_picks_top_n_among_masked_only():
    probs = torch.tensor([[[0.9, 0.1], [0.6, 0.4], [0.2, 0.8], [0.5, 0.5]]])
    masked = torch.tensor([[False, True, True, True]])
    commit, tokens = confidence_commit(probs, masked, 2)
    assert commit.tolist() == [[False, True, True, False]]          # 0.9 is already committed
    assert tokens.tolist() == [[0, 0, 1, 0]]


@torch.no_grad()
def test_a_sample_decodes_the_same_alone_or_in_a_batch(model):
    """Nothing mixes samples: image statistics, norms and attention are per sample."""
    obs = make_obs(model.cfg, n=3, seed=4)
    together = decode(model, obs, horizon=12)
    for i in range(3):
        alone = decode(model, {k: v[i: i + 1] for k, v in obs.items()}, horizon=12)
        assert torch.equal(alone["tokens"][0], together["tokens"][i])
        torch.testing.assert_close(alone["actions"][0], together["actions"][i], atol=1e-5, rtol=1e-5)
