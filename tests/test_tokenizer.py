"""Tokenization: MinMax + N_b shared bins, the text tokens, and the prompt (paper Sec. 4.1)."""
import torch
from hypothesis import given, settings, strategies as st

from conftest import tiny_config
from tbd_vla import Tokenizer, bin_centres, denormalize, normalize, to_bins

lo, hi = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 10.0])


@settings(deadline=None, max_examples=50)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=1, max_size=20), st.sampled_from([4, 16, 64, 512]))
def test_round_trip_is_within_half_a_bin(us, N_b):
    u = torch.tensor(us, dtype=torch.float32)
    back = bin_centres(N_b)[to_bins(u, N_b)]
    assert (back - u).abs().max().item() <= 1.0 / N_b + 1e-6     # half of a bin of width 2 / N_b


@settings(deadline=None, max_examples=50)
@given(st.lists(st.floats(-100, 100, allow_nan=False), min_size=2, max_size=20))
def test_bins_are_monotone_and_values_outside_are_clipped(xs):
    x = torch.tensor(xs, dtype=torch.float32)[:, None].expand(-1, 2)
    u = normalize(x, lo, hi)
    assert (u >= -1).all() and (u <= 1).all()
    b = to_bins(u, 64)
    order = x[:, 0].argsort()
    assert (b[order, 0].diff() >= 0).all()                         # monotone
    assert to_bins(normalize(torch.tensor([[-1e6, 1e6]]), lo, hi), 64).tolist() == [[0, 63]]   # clipped, not wrapped


def test_denormalize_inverts_normalize_inside_the_range():
    x = torch.tensor([[-1.5, 3.0], [2.0, 0.0]])
    torch.testing.assert_close(denormalize(normalize(x, lo, hi), lo, hi), x)


def test_exactly_N_b_centres_symmetric_about_zero():
    c = bin_centres(64)
    assert c.shape == (64,) and abs(c.sum().item()) < 1e-4
    assert c[0].item() == -1 + 1 / 64 and c[-1].item() == 1 - 1 / 64


def decode_text(tok, ids):
    """The inverse of encode_text: word tokens back to words, runs of byte tokens back to UTF-8 text."""
    out, buf = [], bytearray()
    for i in list(ids) + [None]:
        if i is not None and i < 256:
            buf.append(i)
            continue
        if buf:
            out += buf.decode("utf-8", errors="replace").split(" ")
            buf = bytearray()
        if i is not None and i != tok.PAD:
            out.append(tok.words[i - 256])
    return " ".join(out)


@settings(deadline=None, max_examples=60)
@given(st.text(max_size=40))
def test_any_unicode_text_encodes_to_text_tokens_and_decodes_back(s):
    tok = Tokenizer(tiny_config())
    ids = tok.encode_text(s)
    assert all(0 <= i < tok.bin0 for i in ids)                     # only byte and word tokens
    assert decode_text(tok, ids) == " ".join(s.split())


def test_known_words_are_one_token_and_unknown_words_are_bytes():
    tok = Tokenizer(tiny_config())
    assert len(tok.encode_text("reach the red target")) == 4
    assert tok.encode_text("reach the 红") [2:] == list("红".encode("utf-8"))


def test_special_tokens_are_distinct_and_outside_the_bins():
    tok = Tokenizer(tiny_config())
    specials = {tok.ABSENT, tok.MASK, tok.PAD, tok.PH, tok.where0, tok.goal0}
    assert len(specials) == 6 and tok.PAD != tok.MASK
    assert all(s >= tok.bin0 + tok.cfg.N_b for s in specials)


def test_prompt_follows_the_paper_template():
    cfg = tiny_config()
    tok = Tokenizer(cfg)
    ids = tok.prompt_ids(torch.tensor([[1, 2, 3, 4]]), ["reach the red target"])[0].tolist()
    G = 2 * len(cfg.ground_colours)
    body = ids[G:]
    assert body[0] == tok.word_id["State:"] and body[1:5] == [tok.bin0 + b for b in (1, 2, 3, 4)]
    assert body[5:7] == [tok.word_id[","], tok.word_id["Task:"]]
    assert decode_text(tok, body[7: 7 + cfg.max_text]) == "reach the red target"
    assert body[7 + cfg.max_text: 9 + cfg.max_text] == [tok.goal0, tok.goal0 + 1]   # "where is the named target?"
    assert body[9 + cfg.max_text: 13 + cfg.max_text] == [tok.MASK] * 4               # its answer and offset, not yet known
    assert body[13 + cfg.max_text: 15 + cfg.max_text] == [tok.word_id[","], tok.word_id["Actions:"]]
    assert body[15 + cfg.max_text:] == [tok.PH] * (cfg.H_p // cfg.m)
    answered = tok.prompt_ids(torch.tensor([[1, 2, 3, 4]]), ["reach the red target"], torch.tensor([[5, 6, 7, 8]]))[0]
    assert answered[G + 9 + cfg.max_text: G + 13 + cfg.max_text].tolist() == [tok.bin0 + b for b in (5, 6, 7, 8)]
