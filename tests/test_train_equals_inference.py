"""The central test: one pass over the doubled layout gives what K separate inference passes give."""
import torch

from conftest import batch_loss, decode, grounding_of, prefix_of
from policy import model_inputs
from tbd_vla import (KVCache, mask_tokens, masked_cross_entropy, normalize, soft_bin_targets,
                     temporal_shift, to_bins)
from test_no_leakage import layout_logits


def cached_block_losses(model, obs, x0, xt, masked, target=None):
    """The loss computed the inference way: prefill, then for each block a query pass on the KV cache
    followed by writing the clean block. K separate passes instead of one. target: the soft targets
    [N, K*B, N_b] (default: one-hot on x0)."""
    tok = model.tok
    B = model.B
    cache = KVCache(len(model.blocks))
    labels = {k: v for k, v in obs.items() if k.startswith("ground.")}
    images, state, tasks = model_inputs(model, obs)
    ids = grounding_of(model).prompt_ids(model, state, tasks, labels)
    prefix = model.embed_prefix(images, state, tasks, ids)
    anchor = model.embed(torch.full((x0.shape[0], B), tok.MASK))
    idx = list(range(model.P)) + model.slot(0)
    model.forward(torch.cat([prefix, anchor], 1), idx, cache, len(idx))        # prefill: prefix and anchor
    logits = []
    for k in range(model.K):
        query = model.embed(xt[:, k * B: (k + 1) * B])
        logits.append(model.bin_logits(model.forward(query, model.slot(k, noisy=True), cache)))
        if k + 1 < model.K:                                        # block k enters the cache at slot k+1
            clean = model.embed(tok.bin_token(x0[:, k * B: (k + 1) * B]))
            model.forward(clean, model.slot(k + 1), cache, B)
    return masked_cross_entropy(torch.cat(logits, 1), x0 if target is None else target, masked)


@torch.no_grad()
def test_layout_logits_equal_the_cached_block_by_block_decoder(model, obs):
    """For every pass of decode_chunk (n_d = 1 and 2), the doubled layout fed the same context
    (committed blocks in the clean stream, the pass's query in noisy slot k) gives the same logits: with
    the answer the decoder grounded itself, and with a raw teacher-forced goal that is no bin centre (the
    training path must quantize it as inference does before it computes the offset)."""
    state, offset_bins = obs["observation.state"][:, :2], lambda goal: to_bins((goal - state) / 2,
                                                                               model.cfg.N_b)
    for seed in range(100):                  # a raw goal whose unquantized offset would land in other bins
        raw = torch.rand(3, 2, generator=torch.Generator().manual_seed(seed)) * 1.6 - 0.8
        if not torch.equal(offset_bins(raw), offset_bins(model.centres[to_bins(raw, model.cfg.N_b)])):
            break
    else:
        raise AssertionError("no raw goal found whose offset bins depend on the quantization")
    for goal in (None, raw):
        for n_d in (1, 2):
            out = decode(model, obs, horizon=model.cfg.H_p, n_d=n_d, goal=goal)
            trace = out["trace"]
            x0 = out["tokens"]                                         # all K blocks decoded
            for p, lg in enumerate(t["logits"] for t in trace):
                k, s = trace[p]["block"], trace[p]["step"]
                before = trace[p - 1]["tokens"] if s > 0 else torch.full_like(x0, -1)
                blk = slice(k * model.B, (k + 1) * model.B)
                xt = torch.full_like(x0, model.tok.MASK)
                xt[:, blk] = torch.where(before[:, blk] < 0, model.tok.MASK, before[:, blk] + model.tok.bin0)
                train_logits, _ = layout_logits(model, obs, x0, xt, goal=out["goal"] if goal is None else raw)
                torch.testing.assert_close(train_logits[:, k], lg, atol=1e-4, rtol=1e-4)


@torch.no_grad()
def test_doubled_layout_loss_equals_k_separate_cached_passes(model, obs):
    g = torch.Generator().manual_seed(1)
    N = obs["observation.image"].shape[0]
    action = torch.rand(N, model.cfg.H_p, model.cfg.D_a, generator=g) * 2 - 1
    obs = {**obs, "ground.goal": torch.rand(N, 2, generator=g) * 2 - 1}     # teacher-forced goal answers
    batch = {**obs, "action": action}
    u = normalize(action, model.action_lo, model.action_hi).view(N, -1)
    x0, target = to_bins(u, model.cfg.N_b), soft_bin_targets(u, model.cfg.N_b, model.cfg.target_sigma)
    for rule in ("token", "block"):
        model.cfg.mask_rule = rule
        xt, masked = mask_tokens(x0 + model.tok.bin0, model.B, model.tok.MASK, rule,
                                 generator=torch.Generator().manual_seed(2))
        one_pass = batch_loss(model, batch, generator=torch.Generator().manual_seed(2))["action_loss"]
        torch.testing.assert_close(one_pass, cached_block_losses(model, obs, x0, xt, masked, target),
                                   atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_a_pass_that_returns_some_rows_gives_those_rows_of_the_full_pass(model, obs):
    """forward(..., out=rows) runs the last layer on those rows only (training reads the noisy stream and the
    grounding queries, 40% of the layout): the same hidden states as the full pass, row for row."""
    x0 = torch.randint(0, model.cfg.N_b, (3, model.K * model.B), generator=torch.Generator().manual_seed(0))
    clean = temporal_shift(x0 + model.tok.bin0, model.B, model.tok.MASK)
    noisy = torch.full_like(x0, model.tok.MASK)
    x = torch.cat([prefix_of(model, obs, torch.zeros(3, 2)), model.embed(clean), model.embed(noisy)], 1)
    full = model.forward(x)
    for rows in (torch.tensor([0, 5, model.P, model.L - 1]), slice(-model.B, None), torch.arange(model.L)):
        torch.testing.assert_close(model.forward(x, out=rows), full[:, rows], atol=1e-5, rtol=1e-5)
