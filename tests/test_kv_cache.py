"""The prefix KV cache is exact: the same tokens and logits as recomputing the whole sequence every pass
(decode_chunk(use_cache=False), which runs [prefix | anchor, committed blocks < k | noisy block k] each
pass)."""
import torch
from hypothesis import given, settings, strategies as st

from conftest import decode, make_model, make_obs


@settings(deadline=None, max_examples=12)
@given(st.integers(1, 16), st.integers(1, 4), st.integers(0, 9), st.integers(0, 100))
def test_cache_gives_the_same_tokens_and_logits_as_recomputing(horizon, n_d, frozen_steps, seed):
    """Frozen prefixes of up to 9 timesteps include fully frozen blocks (m = 4), which cost no pass."""
    model = make_model(seed % 3)
    obs = make_obs(model.cfg, n=2, seed=seed)
    frozen_steps = min(frozen_steps, horizon)
    frozen = torch.randint(0, model.cfg.N_b, (2, frozen_steps * model.cfg.D_a)) if frozen_steps else None
    a = decode(model, obs, horizon=horizon, n_d=n_d, frozen=frozen)
    b = decode(model, obs, horizon=horizon, n_d=n_d, frozen=frozen, use_cache=False)
    assert torch.equal(a["tokens"], b["tokens"])
    assert a["passes"] == b["passes"]
    for la, lb in zip((t["logits"] for t in a["trace"]), (t["logits"] for t in b["trace"])):
        torch.testing.assert_close(la, lb, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(a["actions"], b["actions"])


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
