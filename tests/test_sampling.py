"""The decoder that commits to one way: sampled commits, and the action read near the committed bin, so that a
two-mode distribution gives one mode's action, not the mean."""
import pytest
import torch
from hypothesis import given, settings, strategies as st

from conftest import decode, make_model, make_obs
from tbd_variants import mode_expectation, sampled_commit
from tbd_vla import bin_centres


def test_sampling_with_a_fixed_generator_repeats_exactly(model, obs):
    run = lambda seed: decode(model, obs, horizon=16, temperature=1.0,
                              generator=torch.Generator().manual_seed(seed))
    a, b, other = run(5), run(5), run(6)
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])
    assert not torch.equal(a["tokens"], other["tokens"])               # the draws come from the generator


def test_a_temperature_near_zero_gives_the_argmax_decoder(model, obs):
    greedy = decode(model, obs, horizon=16)
    cold = decode(model, obs, horizon=16, temperature=1e-6, generator=torch.Generator().manual_seed(0))
    assert torch.equal(greedy["tokens"], cold["tokens"])


def test_sampled_tokens_follow_the_distribution():
    """Oracle: with temperature 1 a token is drawn with its probability (two bins, 0.7 / 0.3)."""
    probs = torch.zeros(4000, 1, 8)
    probs[..., 2], probs[..., 6] = 0.7, 0.3
    _, tokens = sampled_commit(probs, torch.ones(4000, 1, dtype=torch.bool), 1, 1.0,
                               generator=torch.Generator().manual_seed(0))
    assert set(tokens.unique().tolist()) == {2, 6}
    assert abs((tokens == 2).float().mean().item() - 0.7) < 0.03
    _, hot = sampled_commit(probs, torch.ones(4000, 1, dtype=torch.bool), 1, 4.0,
                            generator=torch.Generator().manual_seed(0))
    # (0.7^.25) / (0.7^.25 + 0.3^.25) = 0.553
    assert 0.5 < (hot == 2).float().mean().item() < 0.62


@settings(max_examples=40)
@given(st.integers(0, 10_000), st.integers(0, 5))
def test_the_local_expectation_stays_inside_the_committed_bins_window(seed, window):
    N_b = 16
    g = torch.Generator().manual_seed(seed)
    probs = torch.rand(64, N_b, generator=g) ** 4
    probs = probs / probs.sum(-1, keepdim=True)
    around = torch.randint(0, N_b, (64,), generator=g)
    c = bin_centres(N_b)
    a = mode_expectation(probs, c, window, around)
    lo, hi = c[(around - window).clamp(0, N_b - 1)], c[(around + window).clamp(0, N_b - 1)]
    assert ((a >= lo - 1e-6) & (a <= hi + 1e-6)).all()
    assert torch.equal(mode_expectation(probs, c, 0, around), c[around])


def test_a_window_without_mass_decodes_to_the_committed_bins_centre():
    probs = torch.tensor([[0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    assert mode_expectation(probs, bin_centres(8), 1,
                            torch.tensor([6])).item() == pytest.approx(bin_centres(8)[6].item())


@pytest.mark.parametrize("decoding,window", [("argmax", 0), ("mode", 3)])
def test_a_sampled_chunks_actions_lie_in_the_bins_it_committed(model, obs, decoding, window):
    """The action of each token is read near the token the decoder committed: a decoder that drew the action's
    bin independently of the commit (or averaged over both modes) fails this on an untrained, spread model."""
    out = decode(model, obs, horizon=16, temperature=1.0, decoding=decoding,
                 generator=torch.Generator().manual_seed(0))
    c, lo, hi = model.centres, model.action_lo, model.action_hi
    u = 2 * (out["actions"] - lo) / (hi - lo) - 1                       # back to [-1, 1]
    tokens = out["tokens"].view(u.shape)                               # [N, K_exec*B] -> [N, K_exec*m, D_a]
    N_b = model.cfg.N_b
    assert ((u - c[tokens]).abs() <= window * 2 / N_b + 1e-5).all()
    assert not torch.equal(tokens, decode(model, obs, horizon=16)["tokens"].view(u.shape))  # it sampled


def test_at_temperature_zero_the_decoder_is_the_papers_whatever_the_generator(model, obs):
    """The default decoder is the paper's deterministic one: a generator given to it changes nothing."""
    a = decode(model, obs, horizon=16)
    b = decode(model, obs, horizon=16, temperature=0.0, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a["tokens"], b["tokens"])


def test_unknown_decoding_options_are_refused_by_name(model, obs):
    from policy import TBDPolicy
    with pytest.raises(ValueError, match="temprature"):
        TBDPolicy(model, temprature=1.0)
    with pytest.raises(ValueError, match="temperature"):
        decode(model, obs, temperature=-1.0)
    with pytest.raises(TypeError, match="commit_noise"):              # an option this decoder does not have
        decode(model, obs, commit_noise=1.0)
