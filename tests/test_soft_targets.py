"""Ordinal soft targets (histogram loss): a Gaussian of width sigma bins over the ordered bins; sigma = 0 is
the paper's one-hot cross-entropy."""
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings, strategies as st

from conftest import batch_loss, make_model, make_obs, prefix_of
from tbd_vla import soft_bin_targets, to_bins

values = st.lists(st.floats(-1, 1, allow_nan=False), min_size=1, max_size=16)


@settings(max_examples=50)
@given(values, st.sampled_from([8, 16, 64]), st.floats(0.05, 4.0))
def test_it_is_a_distribution_over_the_bins(u, N_b, sigma):
    p = soft_bin_targets(torch.tensor(u), N_b, sigma)
    assert p.shape == (len(u), N_b) and (p >= 0).all()
    torch.testing.assert_close(p.sum(-1), torch.ones(len(u)))


@settings(max_examples=50)
@given(values, st.sampled_from([8, 16, 64]), st.floats(0.05, 4.0))
def test_it_peaks_at_the_target_bin_and_falls_away_from_it(u, N_b, sigma):
    u = torch.tensor(u)
    p, b = soft_bin_targets(u, N_b, sigma), to_bins(u, N_b)
    for row, k in zip(p, b.tolist()):
        assert row[k] >= row.max() - 1e-6                              # the target bin holds the most mass
        left, right = row[: k + 1], row[k:]
        assert (left[1:] >= left[:-1] - 1e-7).all() and (right[1:] <= right[:-1] + 1e-7).all()   # unimodal


@settings(max_examples=30)
@given(values, st.sampled_from([8, 16, 64]))
def test_sigma_to_zero_gives_the_one_hot_target(u, N_b):
    u = torch.tensor(u)
    one_hot = F.one_hot(to_bins(u, N_b), N_b).float()
    assert torch.equal(soft_bin_targets(u, N_b, 0.0), one_hot)
    # a small sigma: the value lies inside its bin, not on an edge, so the mass concentrates there
    inside = ((u + 1) / 2 * N_b - to_bins(u, N_b) - 0.5).abs() < 0.4
    torch.testing.assert_close(soft_bin_targets(u, N_b, 1e-3)[inside], one_hot[inside], atol=1e-6, rtol=0)


def test_a_near_miss_costs_less_than_a_far_one_only_with_soft_targets():
    target = torch.tensor([0.0])
    near, far = F.one_hot(torch.tensor([33]), 64).float() * 9, F.one_hot(torch.tensor([50]), 64).float() * 9
    for sigma, ordered in ((0.0, False), (1.0, True)):
        p = soft_bin_targets(target, 64, sigma)
        ce_near, ce_far = F.cross_entropy(near, p).item(), F.cross_entropy(far, p).item()
        assert (ce_near < ce_far - 1.0) == ordered, (sigma, ce_near, ce_far)


def test_with_sigma_zero_the_loss_is_the_one_hot_cross_entropy():
    """The action loss with target_sigma=0 equals cross-entropy against the token ids of the chunk."""
    model = make_model(target_sigma=0.0)
    obs = make_obs(model.cfg)
    g = torch.Generator().manual_seed(0)
    batch = {**obs, "action": torch.rand(3, 16, 2, generator=g) * 2 - 1,
             "ground.goal": torch.rand(3, 2, generator=g) * 2 - 1}
    a = batch_loss(model, batch, generator=torch.Generator().manual_seed(1))["action_loss"]
    from tbd_vla import masked_cross_entropy, mask_tokens, normalize, temporal_shift
    u = normalize(batch["action"], model.action_lo, model.action_hi).reshape(3, -1)
    x0 = to_bins(u, 16)
    _, masked = mask_tokens(x0 + model.tok.bin0, model.B, model.tok.MASK,
                            generator=torch.Generator().manual_seed(1))
    prefix = prefix_of(model, obs, batch["ground.goal"])
    x = torch.cat([prefix, model.embed(temporal_shift(x0 + model.tok.bin0, model.B, model.tok.MASK)),
                   model.embed(torch.where(masked, model.tok.MASK, x0 + model.tok.bin0))], 1)
    logits = model.bin_logits(model.forward(x)[:, model.P + x0.shape[1]:])
    torch.testing.assert_close(a, masked_cross_entropy(logits, x0, masked))


@pytest.mark.parametrize("sigma", [-1.0, float("nan"), float("inf")])
def test_a_negative_or_non_finite_sigma_is_refused(sigma):
    with pytest.raises(ValueError, match="target_sigma"):
        make_model(target_sigma=sigma)


@settings(max_examples=30)
@given(st.lists(st.floats(-0.7, 0.7, allow_nan=False), min_size=1, max_size=16),
       st.sampled_from([0.5, 1.0, 2.0]))
def test_its_expectation_is_the_exact_value_not_the_bin_centre(u, sigma):
    """Centred on the value itself, so a model that fits the target perfectly gives back, by expectation
    decoding, the exact action and not its bin's centre (away from the ends, where the tail is cut)."""
    u = torch.tensor(u)
    from tbd_vla import bin_centres, expectation_decode
    a = expectation_decode(soft_bin_targets(u, 64, sigma), bin_centres(64))
    torch.testing.assert_close(a, u, atol=1e-4, rtol=0)
