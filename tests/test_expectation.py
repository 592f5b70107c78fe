"""Expectation decoding a = sum_x p(x) c(x), the argmax ablation (window 0) and the mode-local expectation."""
import torch
from hypothesis import given, settings, strategies as st

from conftest import decode
from tbd_variants import mode_expectation
from tbd_vla import bin_centres, denormalize, expectation_decode


def argmax_decode(p, c):
    return mode_expectation(p, c, 0)


@settings(max_examples=30)
@given(st.integers(2, 128), st.data())
def test_one_hot_gives_the_bin_centre(N_b, data):
    i = data.draw(st.integers(0, N_b - 1))
    c = bin_centres(N_b)
    p = torch.nn.functional.one_hot(torch.tensor(i), N_b).float()
    assert abs(expectation_decode(p, c).item() - c[i].item()) < 1e-6
    assert argmax_decode(p, c).item() == c[i].item()


@settings(max_examples=30)
@given(st.integers(2, 64), st.integers(0, 10_000))
def test_result_always_lies_within_the_range(N_b, seed):
    logits = torch.randn(5, N_b, generator=torch.Generator().manual_seed(seed)) * 10
    a = expectation_decode(logits.softmax(-1), bin_centres(N_b))
    assert (a >= -1).all() and (a <= 1).all()


def test_uniform_distribution_gives_the_middle():
    for N_b in (2, 7, 64, 512):
        assert abs(expectation_decode(torch.full((N_b,), 1.0 / N_b), bin_centres(N_b)).item()) < 1e-5


def test_expectation_interpolates_between_bins_where_argmax_cannot():
    c = bin_centres(4)                                  # [-0.75, -0.25, 0.25, 0.75]
    p = torch.tensor([0.0, 0.5, 0.5, 0.0])
    assert abs(expectation_decode(p, c).item()) < 1e-6
    assert argmax_decode(p, c).item() in (-0.25, 0.25)


@settings(max_examples=30)
@given(st.integers(8, 128), st.integers(0, 10_000))
def test_window_zero_is_exactly_the_centre_of_the_most_likely_bin(N_b, seed):
    p = (torch.randn(6, N_b, generator=torch.Generator().manual_seed(seed)) * 3).softmax(-1)
    c = bin_centres(N_b)
    assert torch.equal(mode_expectation(p, c, 0), c[p.argmax(-1)])


def test_mode_local_expectation_keeps_one_mode_where_the_expectation_averages_two():
    """Two separated modes: the plain expectation lands between them, where neither mode puts any mass;
    the mode-local one stays inside the stronger mode, and interpolates within it."""
    c = bin_centres(64)
    p = torch.zeros(64)
    p[[8, 9, 10]] = torch.tensor([0.1, 0.3, 0.15])           # mode A, with the most likely bin (9)
    p[[50, 51]] = torch.tensor([0.2, 0.25])                  # mode B
    plain, local = expectation_decode(p, c).item(), mode_expectation(p, c, 3).item()
    assert c[11] < plain < c[49]                              # between the modes
    assert c[8] <= local <= c[10] and local != c[9].item()    # inside mode A, not its bin centre
    torch.testing.assert_close(torch.tensor(local), (p[8:11] @ c[8:11]) / p[8:11].sum())


@torch.no_grad()
def test_the_decoder_returns_actions_in_the_action_units_not_normalized():
    """Decoded actions are denormalized with the action statistics (not the state's, and not left in
    [-1, 1]); the model's statistics are non-trivial and differ between state and actions (conftest)."""
    from conftest import make_model, make_obs
    model = make_model()
    obs = make_obs(model.cfg)
    out = decode(model, obs, horizon=8, decoding="argmax")
    lo, hi = model.action_lo, model.action_hi
    u = model.centres[out["tokens"]].view(3, 8, 2)                      # [N, K_exec*B] -> [N, K_exec*m, D_a]
    torch.testing.assert_close(out["actions"], (u + 1) / 2 * (hi - lo) + lo)
    exp = decode(model, obs, horizon=8)["actions"]
    assert (exp >= lo - 1e-6).all() and (exp <= hi + 1e-6).all() and not torch.allclose(exp, out["actions"])


@torch.no_grad()
def test_each_decoding_rule_decodes_the_committed_distributions_the_decoder_returns():
    from conftest import make_model, make_obs
    model = make_model()
    obs = make_obs(model.cfg)
    for decoding, window in (("expectation", None), ("argmax", 0), ("mode", 3)):   # 3: mode_window's default
        out = decode(model, obs, horizon=8, decoding=decoding)
        # [N, K_exec*B] -> [N, K_exec*m, D_a]
        probs = out["probs"]
        if window is None:
            u = expectation_decode(probs, model.centres).view(3, 8, 2)
        else:
            u = mode_expectation(probs, model.centres, window, out["tokens"]).view(3, 8, 2)
        torch.testing.assert_close(out["actions"],
                                   (u + 1) / 2 * (model.action_hi - model.action_lo) + model.action_lo)
        # each token is its distribution's argmax
        assert torch.equal(out["probs"].argmax(-1), out["tokens"])


@torch.no_grad()
def test_each_tokens_probs_are_the_softmax_of_the_pass_that_committed_it_and_the_actions_their_expectation(
        model, obs):
    """Oracle: the trace alone (each pass's logits and the tokens after it): a token's distribution is the
    softmax of the logits of the pass at which it first appears committed, and the action is the
    expectation of the bin centres under it, denormalized with the action ranges."""
    out = decode(model, obs, horizon=16, n_d=3)
    B = model.B
    want = torch.zeros_like(out["probs"])
    before = torch.full_like(out["tokens"], -1)
    for t in out["trace"]:
        blk = slice(t["block"] * B, (t["block"] + 1) * B)
        newly = (before[:, blk] < 0) & (t["tokens"][:, blk] >= 0)           # [N, B]
        rows = want[:, blk]
        rows[newly] = t["logits"].softmax(-1)[newly]
        before = t["tokens"]
    assert (want.sum(-1) > 0).all()                                       # every token committed once
    torch.testing.assert_close(out["probs"], want)
    N_b = model.cfg.N_b
    u = (want @ bin_centres(N_b)).view(want.shape[0], -1, model.cfg.D_a)   # [N, K*B] -> [N, H_p, D_a]
    torch.testing.assert_close(out["actions"], denormalize(u, model.action_lo, model.action_hi))
