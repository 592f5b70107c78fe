"""No information leaks across the doubled layout, checked by behaviour on an untrained model."""
import torch

from conftest import prefix_of
from tbd_vla import temporal_shift


def layout_logits(model, obs, x0, xt, goal=None):
    """Bin logits at every noisy slot for clean chunk x0 and noisy stream xt (bin ids / MASK ids), with the
    goal answers teacher-forced to `goal` (default: the centre of the arena)."""
    tok, P, KB = model.tok, model.P, model.K * model.B
    goal = torch.zeros(x0.shape[0], 2) if goal is None else goal
    prefix = prefix_of(model, obs, goal)
    clean = temporal_shift(x0 + tok.bin0, model.B, tok.MASK)
    x = torch.cat([prefix, model.embed(clean), model.embed(xt)], 1)
    h = model.forward(x)
    return model.bin_logits(h[:, P + KB:]).view(x0.shape[0], model.K, model.B, -1), model.bin_logits(h[:, :P])


def setup(model, obs, seed=0):
    g = torch.Generator().manual_seed(seed)
    N, KB = obs["observation.image"].shape[0], model.K * model.B
    x0 = torch.randint(0, model.cfg.N_b, (N, KB), generator=g)
    xt = torch.where(torch.rand(N, KB, generator=g) < 0.5, model.tok.MASK, x0 + model.tok.bin0)
    return x0, xt


@torch.no_grad()
def test_changing_clean_block_j_changes_only_noisy_blocks_after_j(model, obs):
    x0, xt = setup(model, obs)
    base, base_prefix = layout_logits(model, obs, x0, xt)
    for j in range(model.K):
        x0b = x0.clone()
        x0b[:, j * model.B: (j + 1) * model.B] = (x0b[:, j * model.B: (j + 1) * model.B] + 7) % model.cfg.N_b
        out, out_prefix = layout_logits(model, obs, x0b, xt)
        assert torch.equal(out_prefix, base_prefix)
        for k in range(model.K):
            changed = not torch.allclose(out[:, k], base[:, k], atol=1e-6)
            assert changed == (k > j), f"clean block {j} -> noisy block {k}: changed={changed}"


@torch.no_grad()
def test_changing_noisy_block_k_changes_only_block_k(model, obs):
    x0, xt = setup(model, obs)
    base, base_prefix = layout_logits(model, obs, x0, xt)
    for k in range(model.K):
        xtb = xt.clone()
        xtb[:, k * model.B: (k + 1) * model.B] = model.tok.bin0 + 3
        out, out_prefix = layout_logits(model, obs, x0, xtb)
        assert torch.equal(out_prefix, base_prefix)
        for j in range(model.K):
            changed = not torch.allclose(out[:, j], base[:, j], atol=1e-6)
            assert changed == (j == k), f"noisy block {k} -> block {j}: changed={changed}"


@torch.no_grad()
def test_the_last_clean_block_is_never_input(model, obs):
    """x0[K-1] is only ever a target: the shift drops it from the clean stream."""
    x0, xt = setup(model, obs)
    base, _ = layout_logits(model, obs, x0, xt)
    x0b = x0.clone()
    x0b[:, -model.B:] = (x0b[:, -model.B:] + 5) % model.cfg.N_b
    assert torch.equal(layout_logits(model, obs, x0b, xt)[0], base)


@torch.no_grad()
def test_tokens_inside_a_noisy_block_see_each_other_and_nothing_outside_it_does(model, obs):
    """Within a block the mask is bidirectional: changing token 0 of noisy block k moves the logits of
    every other token of block k (the last one included), and of no token in another block. A mask built
    with K and B swapped keeps the shapes but cuts each block in two, and fails here."""
    x0, _ = setup(model, obs)
    xt = torch.full_like(x0, model.tok.MASK)
    base, _ = layout_logits(model, obs, x0, xt)
    B = model.B
    for k in range(model.K):
        xb = xt.clone()
        xb[:, k * B] = x0[:, k * B] + model.tok.bin0                  # reveal token 0 of block k
        out, _ = layout_logits(model, obs, x0, xb)
        moved = (out - base).abs().amax(dim=(0, 3))                     # [K, B]
        assert (moved[k, 1:] > 1e-6).all(), (k, moved[k])
        assert (moved[torch.arange(model.K) != k] == 0).all()
