"""The prefix KV cache is exact: the same tokens and logits as recomputing the whole sequence every pass
(decode_chunk(use_cache=False), which runs [prefix | anchor, committed blocks < k | noisy block k] each
pass)."""
import torch
from hypothesis import example, given, settings, strategies as st

from conftest import decode, make_model, make_obs


@settings(max_examples=12)
@given(st.integers(1, 16), st.integers(1, 4), st.integers(0, 9), st.integers(0, 100))
@example(horizon=1, n_d=2, frozen_steps=1, seed=100)                    # two tokens' confidences tie
def test_cache_gives_the_same_tokens_and_logits_as_recomputing(horizon, n_d, frozen_steps, seed):
    """Frozen prefixes of up to 9 timesteps include fully frozen blocks (m = 4), which cost no pass."""
    model = make_model(seed % 3)
    obs = make_obs(model.cfg, n=2, seed=seed)
    frozen_steps = min(frozen_steps, horizon)
    frozen = torch.randint(0, model.cfg.N_b, (2, frozen_steps * model.cfg.D_a)) if frozen_steps else None
    a = decode(model, obs, horizon=horizon, n_d=n_d, frozen=frozen)
    b = decode(model, obs, horizon=horizon, n_d=n_d, frozen=frozen, use_cache=False)
    assert a["passes"] == b["passes"]
    for ta, tb in zip(a["trace"], b["trace"]):
        torch.testing.assert_close(ta["logits"], tb["logits"], atol=1e-4, rtol=1e-4)
        if commits_differ_only_at_a_tie(ta, tb):
            return                          # from here on the two runs see different contexts
    assert torch.equal(a["tokens"], b["tokens"])
    torch.testing.assert_close(a["actions"], b["actions"])


@settings(max_examples=10)
@given(st.sampled_from([1, 2, 4]), st.integers(1, 3), st.integers(1, 3), st.sampled_from([0.0, 1.0]),
       st.integers(0, 100))
def test_cache_is_exact_for_any_block_size_block_count_and_action_dim_and_when_sampling(m, K, D_a,
                                                                                      temperature, seed):
    """m = 1 (one timestep a block), K = 1 (one block a chunk), D_a of 1 or 3, and a sampling decoder
    (each path with its own generator from the same seed)."""
    model = make_model(seed % 3, m=m, H_p=m * K, H_a=m * K, D_a=D_a, n_d=min(2, m * D_a))
    obs = make_obs(model.cfg, n=2, seed=seed)
    runs = [decode(model, obs, horizon=m * K, temperature=temperature, use_cache=cache,
                   generator=torch.Generator().manual_seed(seed)) for cache in (True, False)]
    a, b = runs
    assert a["passes"] == b["passes"] == K * min(2, m * D_a)
    for ta, tb in zip(a["trace"], b["trace"]):
        torch.testing.assert_close(ta["logits"], tb["logits"], atol=1e-4, rtol=1e-4)
        if commits_differ_only_at_a_tie(ta, tb):
            return
    assert torch.equal(a["tokens"], b["tokens"])
    torch.testing.assert_close(a["actions"], b["actions"])


def commits_differ_only_at_a_tie(ta, tb):
    """False when a pass commits the same tokens in both runs. When it does not, the tokens committed by
    one run only must have confidences equal to float rounding (an untrained model can give two tokens
    the same top probability, and 1e-6 of rounding then picks either): a tie, not a cache error."""
    one_only = (ta["tokens"] >= 0) != (tb["tokens"] >= 0)                        # [N, B]
    both = (ta["tokens"] >= 0) & (tb["tokens"] >= 0)
    assert torch.equal(ta["tokens"][both], tb["tokens"][both])
    if not one_only.any():
        return False
    conf = ta["logits"].softmax(-1).amax(-1)                                     # [N, B]
    for row in range(len(conf)):
        tied = conf[row][one_only[row]]
        assert len(tied) == 0 or tied.max() - tied.min() < 1e-5, (row, tied)
    return True


@torch.no_grad()
def test_query_passes_never_write_the_cache(model, obs):
    """After decoding, the cache holds exactly prefix + anchor + the committed blocks before the last.
    The grounding pass first writes the prefix up to the goal answers, which it has not computed yet."""
    lens = []
    orig = model.forward

    def spy(x, idx=None, cache=None, n_write=0, out=None):
        h = orig(x, idx, cache, n_write, out)
        lens.append((cache.k[0].shape[2], len(cache.idx)))
        return h

    model.forward = spy
    decode(model, obs, horizon=12, n_d=2)           # 3 blocks, 2 passes each
    P, B = model.P, model.B
    A = model.spans["answer"].start
    assert [k for k, _ in lens] == [A, P + B, P + B, P + 2 * B, P + 2 * B, P + 3 * B, P + 3 * B]
    assert all(k == n for k, n in lens)                           # the cache's index list follows its keys
