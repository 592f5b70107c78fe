"""Masked block-diffusion training: the forward process (Eq. 1) and the loss over masked tokens only."""
import torch
from hypothesis import given, settings, strategies as st

from conftest import batch_loss
from tbd_vla import mask_tokens, masked_cross_entropy

MASK = 99


def test_unmasked_targets_get_no_gradient():
    logits = torch.randn(2, 6, 5, requires_grad=True)
    target = torch.randint(0, 5, (2, 6))
    masked = torch.tensor([[True, False, True, False, False, True], [False] * 6])
    masked_cross_entropy(logits, target, masked).backward()
    assert (logits.grad[~masked] == 0).all()
    assert (logits.grad[masked].abs().sum(-1) > 0).all()


def test_loss_is_cross_entropy_averaged_over_every_masked_token_of_the_batch():
    """Against F.cross_entropy over the masked tokens alone (uneven counts per sample, one-hot and soft
    targets), and per sample for reduction='none'. Kills: dividing by all tokens, or averaging the samples'
    means (they differ when the samples mask different numbers of tokens)."""
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 7, 5, generator=g)
    target = torch.randint(0, 5, (3, 7), generator=g)
    soft = torch.rand(3, 7, 5, generator=g).softmax(-1)
    masked = torch.tensor([[1, 1, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 0, 1], [0, 0, 0, 1, 0, 0, 0]]).bool()
    for t in (target, soft):
        want = torch.nn.functional.cross_entropy(logits[masked], t[masked])
        torch.testing.assert_close(masked_cross_entropy(logits, t, masked), want)
        per_sample = torch.stack([torch.nn.functional.cross_entropy(logits[i][masked[i]], t[i][masked[i]])
                                  for i in range(3)])
        torch.testing.assert_close(masked_cross_entropy(logits, t, masked, reduction="none"), per_sample)


def test_loss_is_guarded_when_nothing_is_masked():
    logits = torch.randn(2, 4, 3, requires_grad=True)
    loss = masked_cross_entropy(logits, torch.zeros(2, 4, dtype=torch.long),
                                torch.zeros(2, 4, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(logits.grad).all()


@settings(max_examples=20)
@given(st.sampled_from(["token", "block"]), st.integers(1, 4), st.integers(1, 6), st.integers(0, 1000))
def test_masking_only_replaces_tokens_by_mask(rule, K, B, seed):
    x0 = torch.randint(0, 50, (3, K * B))
    xt, masked = mask_tokens(x0, B, MASK, rule, generator=torch.Generator().manual_seed(seed))
    assert torch.equal(xt[masked], torch.full_like(xt[masked], MASK))
    assert torch.equal(xt[~masked], x0[~masked])


def test_token_rule_masks_each_token_at_rate_one_half_independently():
    """t ~ U(0, 1) per token: each token is masked with probability 1/2, and a whole block of B = 8 with
    2^-8. Kills: the mask drawn as `uniform < 0.9 * t` (rate 0.45), or one t per block (full share 1/9)."""
    x0 = torch.zeros(20000, 16, dtype=torch.long)
    _, masked = mask_tokens(x0, 8, MASK, "token", generator=torch.Generator().manual_seed(0))
    assert abs(masked.float().mean().item() - 0.5) < 0.01
    assert abs(masked.view(-1, 2, 8).all(-1).float().mean().item() - 2 ** -8) < 0.003


def test_block_rule_masks_at_the_rates_its_parameters_give():
    """One t_k ~ U(0, 1) per block, the block fully masked with probability p_full (block 0: also
    p_full_first). Token rate: f + (1 - f) / 2; whole block: f + (1 - f) / (B + 1), with f = 0.25 for
    blocks 1.. and 1 - 0.75 * 0.5 = 0.625 for block 0. Kills: `uniform < 0.9 * t`, p_full_first ignored,
    block 0 not fully masked more often than the others."""
    x0 = torch.zeros(20000, 32, dtype=torch.long)
    _, masked = mask_tokens(x0, 8, MASK, "block", p_full=0.25, p_full_first=0.5,
                            generator=torch.Generator().manual_seed(0))
    blocks = masked.view(-1, 4, 8).float()                                   # [N, K*B] -> [N, K, B]
    full = torch.tensor([0.625] + [0.25] * 3)
    torch.testing.assert_close(blocks.mean((0, 2)), full + (1 - full) / 2, atol=0.012, rtol=0)
    torch.testing.assert_close(blocks.all(-1).float().mean(0), full + (1 - full) / 9, atol=0.012, rtol=0)


def test_bf16_autocast_on_a_cpu_keeps_attention_and_the_loss_in_fp32(model, obs, monkeypatch):
    """train.py --cpu_bf16=True: the matrix multiplies run in bf16, attention in fp32 (the CPU's bf16
    attention backward is slower), and the loss is computed in fp32."""
    import torch.nn.functional as F
    seen, sdpa = [], F.scaled_dot_product_attention
    monkeypatch.setattr(F, "scaled_dot_product_attention", lambda q, k, v,
                        **kw: seen.append(q.dtype) or sdpa(q, k, v, **kw))
    g = torch.Generator().manual_seed(0)
    N = obs["observation.image"].shape[0]
    batch = {**obs, "action": torch.rand(N, model.cfg.H_p, model.cfg.D_a, generator=g) * 0.4 - 0.2,
             "ground.goal": torch.rand(N, 2, generator=g) * 2 - 1}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = batch_loss(model.train(), batch)
        h = model.blocks[0].mlp[0](torch.zeros(1, model.cfg.d_model))
    assert h.dtype == torch.bfloat16                                   # autocast is on for the linears
    assert seen and set(seen) == {torch.float32}
    assert out["loss"].dtype == torch.float32 and torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
