"""The block-diffusion attention mask over [prefix | clean stream | noisy stream] (the paper's Sec. 4.2)."""
import torch
from hypothesis import given, settings, strategies as st

from tbd_vla import block_diffusion_mask, layout_positions


def oracle(P, K, B):
    """Brute-force, pair by pair, straight from the rules in words."""
    L = P + 2 * K * B

    def where(i):
        if i < P:
            return ("prefix", None)
        j = i - P
        return ("clean", j // B) if j < K * B else ("noisy", (j - K * B) // B)

    M = torch.zeros(L, L, dtype=torch.bool)
    for q in range(L):
        for k in range(L):
            (qk, qs), (kk, ks) = where(q), where(k)
            if qk == "prefix":
                M[q, k] = kk == "prefix" and k <= q
            elif qk == "clean":
                M[q, k] = kk == "prefix" or (kk == "clean" and ks <= qs)
            else:
                M[q, k] = kk == "prefix" or (kk == "clean" and ks <= qs) or (kk == "noisy" and ks == qs)
    return M


dims = st.tuples(st.integers(0, 6), st.integers(1, 4), st.integers(1, 4))


@settings(max_examples=40)
@given(dims)
def test_mask_equals_brute_force_rule(d):
    M = block_diffusion_mask(*d)
    assert M.dtype == torch.bool
    assert torch.equal(M, oracle(*d))


@settings(max_examples=40)
@given(dims)
def test_prefix_never_sees_an_action_slot(d):
    P, K, B = d
    assert not block_diffusion_mask(P, K, B)[:P, P:].any()


@settings(max_examples=40)
@given(dims)
def test_no_slot_sees_another_noisy_slot(d):
    P, K, B = d
    M = block_diffusion_mask(P, K, B)
    n0 = P + K * B
    assert not M[:n0, n0:].any()                       # prefix and clean stream never see the noisy stream
    for k in range(K):
        rows = M[n0 + k * B: n0 + (k + 1) * B, n0:]
        allowed = torch.zeros(K * B, dtype=torch.bool)
        allowed[k * B: (k + 1) * B] = True
        assert torch.equal(rows, allowed.expand_as(rows))


def test_every_row_attends_to_itself():
    M = block_diffusion_mask(5, 4, 3)
    assert M.diagonal().all()                          # SDPA would return NaN for an all-False row


def test_noisy_and_clean_slot_k_share_positions_the_temporal_shift():
    P, K, B = 5, 4, 3
    pos = layout_positions(P, K, B)
    assert torch.equal(pos[:P], torch.arange(P))
    assert torch.equal(pos[P: P + K * B], pos[P + K * B:])
    assert torch.equal(pos[P: P + K * B], P + torch.arange(K * B))


def mask_grid(prefix_len, num_blocks, block_len):
    """The mask as text: one row per query, '#' = may attend. Row labels: p prefix, cK clean, nK noisy."""
    M, P, K, B = block_diffusion_mask(prefix_len, num_blocks, block_len), prefix_len, num_blocks, block_len
    labels = ["p "] * P + [f"c{(i // B)}" for i in range(K * B)] + [f"n{(i // B)}" for i in range(K * B)]
    return "\n".join(f"{labels[r]} " + "".join("#" if x else "." for x in row.tolist()) for r,
                     row in enumerate(M))


def test_mask_grid_draws_one_row_per_query():
    g = mask_grid(2, 2, 2).splitlines()
    assert len(g) == 2 + 2 * 2 * 2
    assert g[0] == "p  #........."
    assert g[-1] == "n1 ######..##"


def test_the_mask_picture_fills_exactly_the_cells_that_may_attend(tmp_path):
    """docs/figures.py draws docs/mask.png from block_diffusion_mask itself: a cell is coloured iff the
    query (row) may attend to the key (column)."""
    import os
    import sys
    from PIL import Image
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs"))
    import figures
    P, K, B = 3, 3, 2
    figures.draw_mask(P, K, B, tmp_path / "m.png", cell=6)
    img, mask = Image.open(tmp_path / "m.png").convert("RGB"), block_diffusion_mask(P, K, B)
    for q in range(mask.shape[0]):
        for k in range(mask.shape[1]):
            pixel = img.getpixel((70 + k * 6 + 3, 70 + q * 6 + 3))       # the centre of cell (q, k)
            assert (pixel != (255, 255, 255)) == bool(mask[q, k]), (q, k, pixel)
