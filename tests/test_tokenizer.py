"""Tokenization: MinMax + N_b shared bins, the text tokens, and the prompt (paper Sec. 4.1)."""
import re
import zlib

import torch
from hypothesis import given, settings, strategies as st

from conftest import grounding_of, make_model, tiny_config, tiny_options
from data import reach2d as R
from tbd_grounding import Grounding, answer_bins, split_options
from tbd_vla import TBDConfig, Tokenizer, bin_centres, denormalize, normalize, one_edit, to_bins

lo, hi = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 10.0])


def grounding_tokenizer():
    """The tokenizer the grounding part gives the tiny model: the paper's, with its query spans."""
    cfg, g = split_options(tiny_options())
    return Grounding(g, cfg).tokenizer


@settings(max_examples=50)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=1, max_size=20),
       st.sampled_from([4, 16, 64, 512]))
def test_round_trip_is_within_half_a_bin(us, N_b):
    u = torch.tensor(us, dtype=torch.float32)
    back = bin_centres(N_b)[to_bins(u, N_b)]
    assert (back - u).abs().max().item() <= 1.0 / N_b + 1e-6     # half of a bin of width 2 / N_b


@settings(max_examples=50)
@given(st.lists(st.floats(-100, 100, allow_nan=False), min_size=2, max_size=20))
def test_bins_are_monotone_and_values_outside_are_clipped(xs):
    x = torch.tensor(xs, dtype=torch.float32)[:, None].expand(-1, 2)
    u = normalize(x, lo, hi)
    assert (u >= -1).all() and (u <= 1).all()
    b = to_bins(u, 64)
    order = x[:, 0].argsort()
    assert (b[order, 0].diff() >= 0).all()                         # monotone
    # clipped, not wrapped
    assert to_bins(normalize(torch.tensor([[-1e6, 1e6]]), lo, hi), 64).tolist() == [[0, 63]]


def test_denormalize_inverts_normalize_inside_the_range():
    x = torch.tensor([[-1.5, 3.0], [2.0, 0.0]])
    torch.testing.assert_close(denormalize(normalize(x, lo, hi), lo, hi), x)


def test_a_zero_width_range_maps_to_one_fixed_bin_whatever_the_float_noise():
    """A dimension whose min equals its max (a constant in the data) reads as -1, the first bin, for its
    value and any float noise around it, and decodes back to that value; the other dimension is untouched.
    Kills: dividing by the clamped width (noise of 1e-9 jumps to the last bin or the middle one)."""
    lo, hi = torch.tensor([0.3, -1.0]), torch.tensor([0.3, 1.0])
    noise = torch.tensor([0.0, 1e-9, -1e-9, 1e-7, -1e-7, 3e-8])
    x = torch.stack([0.3 + noise, torch.linspace(-1, 1, 6)], 1)          # [6, 2]
    u = normalize(x, lo, hi)
    assert (u[:, 0] == -1).all() and (to_bins(u[:, 0], 64) == 0).all()
    torch.testing.assert_close(u[:, 1], x[:, 1])
    torch.testing.assert_close(denormalize(u, lo, hi)[:, 0], torch.full((6,), 0.3))


def test_exactly_N_b_centres_symmetric_about_zero():
    c = bin_centres(64)
    assert c.shape == (64,) and abs(c.sum().item()) < 1e-4
    assert c[0].item() == -1 + 1 / 64 and c[-1].item() == 1 - 1 / 64


def words_of(tok, ids):
    """Known-word tokens back to words; a hashed (unknown) word shows as '?'."""
    return " ".join(tok.words[i - tok.cfg.unknown_buckets] if i >= tok.cfg.unknown_buckets else "?"
                    for i in ids if i != tok.PAD)


def brute_one_edit(a, b):
    """The oracle for one_edit: every string one drop, insertion, change or neighbour swap away from a."""
    letters = set(a + b)
    near = {a[:i] + a[i + 1:] for i in range(len(a))} | {a[:i] + x
                                                         + a[i:] for i in range(len(a) + 1) for x in letters}
    near |= {a[:i] + x + a[i + 1:] for i in range(len(a)) for x in letters}
    near |= {a[:i] + a[i + 1] + a[i] + a[i + 2:] for i in range(len(a) - 1)}
    return b in near - {a}


@settings(max_examples=200)
@given(st.text("abc", max_size=5), st.text("abc", max_size=5))
def test_one_edit_agrees_with_the_brute_force_rule(a, b):
    assert one_edit(a, b) == brute_one_edit(a, b)


@settings(max_examples=60)
@given(st.lists(st.text(min_size=1, max_size=8), max_size=12))
def test_any_text_is_one_token_per_word_and_never_a_bin_or_special(words):
    tok = Tokenizer(tiny_config())
    text = " ".join(words)
    ids = tok.encode_text(text)
    assert len(ids) == len(re.findall(r"[^\W_]+(?:'[^\W_]+)?", text.lower()))      # one token per word
    assert all(0 <= i < tok.bin0 for i in ids)                      # bucket and word tokens only


def test_known_words_typos_and_case_read_as_the_word_and_others_hash_stably():
    tok = Tokenizer(tiny_config())
    assert words_of(tok, tok.encode_text("Reach the RED target!")) == "reach the red target"
    # neighbour swaps
    assert words_of(tok, tok.encode_text("reach teh rde targte")) == "reach the red target"
    assert words_of(tok, tok.encode_text("reach the redd blu target")) == "reach the red blue target"
    assert words_of(tok, tok.encode_text("please reach the ruby target")) == "? reach the ? target"
    ruby = tok.encode_text("ruby")[0]
    assert ruby == zlib.crc32(b"ruby") % tok.cfg.unknown_buckets                # the same id in every process
    assert len({tok.encode_text(w)[0] for w in ("ruby", "navy", "gold", "lime", "crimson")}) > 1


def test_a_typo_close_to_two_known_words_is_not_guessed():
    tok = Tokenizer(tiny_config(words=("red", "rod", "target")))
    # one edit from red and from rod
    assert tok.encode_text("rid")[0] < tok.cfg.unknown_buckets


def test_twelve_word_instructions_fit_the_default_prompt():
    tok = Tokenizer(TBDConfig(words=R.VOCAB))
    text = "hey could you please make your way over to that red marker"
    assert len(text.split()) == 12 and len(tok.encode_text(text)) == 12 <= tok.cfg.max_text
    tok.prompt_ids(torch.zeros(1, 4, dtype=torch.long), [text])                    # accepted


def test_special_tokens_are_distinct_and_outside_the_bins():
    tok = grounding_tokenizer()
    queries = tok.fill["colour_queries"][0], tok.fill["goal_queries"][0]
    specials = {tok.ABSENT, tok.MASK, tok.PAD, tok.PH, *queries}
    assert len(specials) == 6 and tok.PAD != tok.MASK
    assert all(s >= tok.bin0 + tok.cfg.N_b for s in specials)


def test_prompt_follows_the_paper_template():
    cfg = tiny_config()
    tok = grounding_tokenizer()
    goal0 = tok.fill["goal_queries"][0]
    ids = tok.prompt_ids(torch.tensor([[1, 2, 3, 4]]), ["reach the red target"])[0].tolist()
    G = 2 * len(split_options(tiny_options())[1].ground_colours)
    body = ids[G:]
    assert body[0] == tok.word_id["State:"] and body[1:5] == [tok.bin0 + b for b in (1, 2, 3, 4)]
    assert body[5:7] == [tok.word_id[","], tok.word_id["Task:"]]
    assert words_of(tok, body[7: 7 + cfg.max_text]) == "reach the red target"
    # "where is the named target?"
    assert body[7 + cfg.max_text: 9 + cfg.max_text] == [goal0, goal0 + 1]
    # its answer and offset, not yet known
    assert body[9 + cfg.max_text: 13 + cfg.max_text] == [tok.MASK] * 4
    assert body[13 + cfg.max_text: 15 + cfg.max_text] == [tok.word_id[","], tok.word_id["Actions:"]]
    assert body[15 + cfg.max_text:] == [tok.PH] * (cfg.H_p // cfg.m)
    # the grounding part's prompt step writes the (teacher-forced) answer there, and nothing else
    model = make_model()
    g = grounding_of(model)
    state = torch.zeros(1, cfg.D_s)
    goal = torch.tensor([[0.5, -0.25]])
    plain = model.prompt_ids(state, ["reach the red target"])
    answered = g.prompt_ids(model, state, ["reach the red target"], {"ground.goal": goal})[0]
    span = slice(G + 9 + cfg.max_text, G + 13 + cfg.max_text)
    assert answered[span].tolist() == tok.bin_token(answer_bins(model, g.cfg, goal, state))[0].tolist()
    keep = torch.ones_like(answered, dtype=torch.bool)
    keep[span] = False
    assert torch.equal(answered[keep], plain[0][keep])
