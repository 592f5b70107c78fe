"""Soft in-painting: the frozen tokens of real-time chunking as a prior the model may revise
(tbd_vla.in_painting_prior, decode_chunk(soft=(steps, width)), TBDPolicy(soft=...))."""
import pytest
import torch
from hypothesis import given, settings, strategies as st

from conftest import decode, grounding_of, make_model, make_obs


def random_bins(model, steps, seed):
    """Frozen bins [3, steps * D_a], as an earlier plan would give."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, model.cfg.N_b, (3, steps * model.cfg.D_a), generator=g)
from policy import TBDPolicy
from tbd_variants import in_painting_prior, soft_in_painting


@settings(max_examples=25)
@given(N_b=st.integers(2, 64), width=st.floats(0.1, 50.0), seed=st.integers(0, 1000))
def test_the_prior_peaks_at_the_frozen_bin_and_falls_with_distance(N_b, width, seed):
    bins = torch.randint(0, N_b, (2, 3), generator=torch.Generator().manual_seed(seed))
    prior = in_painting_prior(bins, N_b, width)                            # [2, 3, N_b]
    assert torch.equal(prior.argmax(-1), bins)
    distance = (torch.arange(N_b) - bins[..., None]).abs()
    for i in range(2):
        for j in range(3):
            order = distance[i, j].argsort(stable=True)
            assert (prior[i, j][order].diff() <= 0).all()         # nearer bins never less likely


@torch.no_grad()
def test_a_vanishing_width_is_hard_in_painting(model, obs):
    frozen = random_bins(model, 4, seed=1)
    hard = decode(model, obs, horizon=12, frozen=frozen)
    soft = decode(model, obs, horizon=12, frozen=frozen, soft=(4, 1e-3))
    assert torch.equal(soft["tokens"], hard["tokens"])
    assert soft["passes"] == hard["passes"] + model.cfg.n_d          # the soft block is decoded


@torch.no_grad()
def test_a_vast_width_is_naive_switching(model, obs):
    frozen = random_bins(model, 4, seed=2)
    naive = decode(model, obs, horizon=12)
    soft = decode(model, obs, horizon=12, frozen=frozen, soft=(4, 1e6))
    assert torch.equal(soft["tokens"], naive["tokens"])


@torch.no_grad()
def test_only_the_last_steps_are_soft_and_the_rest_come_back_exactly(model, obs):
    D_a = model.cfg.D_a
    frozen = random_bins(model, 6, seed=3)
    out = decode(model, obs, horizon=12, frozen=frozen, soft=(2, 1e6))
    assert torch.equal(out["tokens"][:, :4 * D_a], frozen[:, :4 * D_a])
    assert not torch.equal(out["tokens"][:, 4 * D_a:6 * D_a], frozen[:, 4 * D_a:])   # revised freely
    kept, prior = soft_in_painting(frozen, (2, 1.0), model.cfg.N_b, D_a)
    assert torch.equal(kept, frozen[:, :4 * D_a]) and prior.shape == (3, 6 * D_a, model.cfg.N_b)


@torch.no_grad()
def test_the_cache_gives_the_same_soft_decode_as_recomputing(model, obs):
    frozen = random_bins(model, 5, seed=4)
    a = decode(model, obs, horizon=12, frozen=frozen, soft=(3, 2.0))
    b = decode(model, obs, horizon=12, frozen=frozen, soft=(3, 2.0), use_cache=False)
    assert torch.equal(a["tokens"], b["tokens"])
    torch.testing.assert_close(a["probs"], b["probs"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("soft, problem", [((2, 0.0), "width must be > 0"), ((2, float("nan")), "width"),
                                           ((-1, 2.0), "int steps >= 0"), ((1.5, 2.0), "int steps"),
                                           ((2,), "steps, width")])
def test_a_bad_soft_setting_is_named(model, obs, soft, problem):
    frozen = random_bins(model, 2, seed=5)
    with pytest.raises(ValueError, match=problem):
        decode(model, obs, horizon=8, frozen=frozen, soft=soft)


def test_a_soft_prefix_is_checked_like_a_hard_one(model, obs):
    with pytest.raises(ValueError, match="frozen must be"):             # longer than the chunk decoded
        decode(model, obs, horizon=4, frozen=random_bins(model, 6, seed=6), soft=(6, 2.0))
    with pytest.raises(ValueError, match="frozen must be"):             # a soft bin out of range
        decode(model, obs, horizon=8, frozen=random_bins(model, 2, seed=7) + model.cfg.N_b, soft=(2, 2.0))


@torch.no_grad()
def test_the_policy_passes_soft_on_to_each_in_painted_chunk_and_saves_it(tmp_path):
    model = make_model()
    model.set_stats([-2.0] * 4, [2.0] * 4, [-0.5, -0.2], [0.5, 0.3])
    seen = []
    decode_chunk = model.decode_chunk
    model.decode_chunk = lambda *a, **kw: seen.append(kw) or decode_chunk(*a, **kw)
    policy = TBDPolicy(model, grounding_of(model), H_a=8, latency=4, rtc="rtc", soft=(2, 3.0))
    for t in range(8):
        policy.select_action(make_obs(model.cfg, n=2, seed=t))
    assert seen[0]["frozen"] is None and "prior" not in seen[0]          # the first chunk: nothing frozen
    D_a, N_b = model.cfg.D_a, model.cfg.N_b
    assert seen[1]["frozen"].shape == (2, 2 * D_a)                # 4 steps frozen, the last 2 of them soft
    assert seen[1]["prior"].shape == (2, 4 * D_a, N_b)
    assert torch.equal(seen[1]["prior"].argmax(-1)[:, :2 * D_a], seen[1]["frozen"])   # one plan for both
    policy.save_pretrained(tmp_path)
    assert tuple(TBDPolicy.from_pretrained(tmp_path).decode_options["soft"]) == (2, 3.0)
