"""Research variants: options of decoding and training that no default uses, measured in
docs/results.md. Each plugs into one argument of tbd_vla.TBDVLA:

    mode-local decoding   decoding='mode'       decode_chunk(read_out=): the expectation near the
                                                committed bin only
    sampling              temperature > 0       decode_chunk(commit=): the candidate bin is drawn
    soft in-painting      soft=(steps, width)   decode_chunk(frozen=, prior=): a prior, not a freeze
    training-time RTC     'action.prefix_steps'  loss(mask=): a given prefix, as at inference

decoder_options turns the options as policy.py and sample.py take them into those arguments;
with every option at its default they are the paper's decoder.
"""
import torch
import torch.nn.functional as F

from tbd_vla import check, mask_tokens, uniform

DECODINGS = ("expectation", "argmax", "mode")
DEFAULTS = {"mode_window": 3, "temperature": 0.0}   # the options' values when not given: no variant


def sampled_commit(probs, masked, n, temperature, generator=None):
    """confidence_commit with each candidate bin drawn from probs^(1 / temperature)
    (Gumbel-max), its confidence being its probability. -> (commit [N, B], bins [N, B])."""
    u = uniform(probs.shape, generator, probs.device).clamp(1e-12, 1 - 1e-12)
    logp = probs.clamp_min(1e-30).log()
    bins = (logp / temperature - torch.log(-torch.log(u))).argmax(-1)
    conf = probs.gather(-1, bins[..., None])[..., 0]
    top = conf.masked_fill(~masked, -float("inf")).topk(n, dim=1).indices
    return torch.zeros_like(masked).scatter_(1, top, True) & masked, bins


def mode_expectation(probs, centres, window, around=None):
    """The expectation over the bins within `window` of the bin `around` [...] (default: the
    argmax) only, renormalized, so two modes are never averaged; window = 0 is that bin's
    centre. probs [..., N_b] -> [...]."""
    at = probs.argmax(-1, keepdim=True) if around is None else around[..., None]
    near = (torch.arange(probs.shape[-1], device=probs.device) - at).abs() <= window
    local = probs * near
    mass = local.sum(-1, keepdim=True)  # 0 only if the window holds no mass
    probs = torch.where(mass > 0, local / mass.clamp_min(1e-30),
                        F.one_hot(at[..., 0], probs.shape[-1]).to(probs.dtype))
    return probs @ centres


def in_paint_prefix(masked, n_given, block_len):
    """Training-time real-time chunking: sample i's first n_given[i] tokens are given (unmasked,
    no loss) and the rest of their block fully masked, as at inference; n_given = 0 keeps a row.
    masked [N, K*B], n_given [N] -> [N, K*B]."""
    j = torch.arange(masked.shape[1], device=masked.device)[None]  # [1, K*B]
    n = n_given.to(masked.device)[:, None]  # [N, 1]
    rest_of_block = (j // block_len == n // block_len) & (n > 0)
    return (masked | rest_of_block) & ~(j < n)


def given_prefix_mask(model, prefix_steps, generator=None):
    """TBDVLA.loss's mask= for training-time RTC: mask_tokens by the model's config, then
    sample i's first prefix_steps[i] timesteps given (in_paint_prefix)."""
    c = model.cfg

    def mask(x0):
        _, masked = mask_tokens(x0, model.B, model.tok.MASK, c.mask_rule, c.p_full,
                                c.p_full_first, generator)
        masked = in_paint_prefix(masked, prefix_steps * c.D_a, model.B)
        return torch.where(masked, model.tok.MASK, x0), masked
    return mask


def in_painting_prior(bins, N_b, width):
    """Soft in-painting (not in the paper, whose Sec. 4.3 freezes; after the guidance weights of
    Black et al. 2026): instead of freezing an earlier plan's bins, decode those tokens with the
    plan as a prior the model may revise: a Gaussian log-prior of `width` bins around each,
    added to its logits. width -> 0 is hard in-painting, a large width naive switching.
    bins [N, T] -> [N, T, N_b]."""
    if not width > 0:
        raise ValueError(f"the prior's width must be > 0 bins, got {width}")
    d = torch.arange(N_b, device=bins.device) - bins[..., None]  # [N, T, N_b]
    return -0.5 * (d / width) ** 2


def soft_in_painting(frozen, soft, N_b, D_a):
    """Split frozen bins [N, F] by soft=(steps, width): the first F - steps * D_a stay hard, and
    a prior [N, F, N_b] pulls the last steps * D_a toward their bins (soft=None: all hard)."""
    if soft is None:
        return frozen, None
    if len(soft) != 2 or not isinstance(soft[0], int) or soft[0] < 0:
        raise ValueError(f"soft must be (steps, width) with an int steps >= 0, got {soft!r}")
    prior = in_painting_prior(frozen, N_b, soft[1])
    return frozen[:, :max(frozen.shape[1] - soft[0] * D_a, 0)], prior


def decoder_options(model, frozen=None, generator=None, decoding=None,
                    mode_window=DEFAULTS["mode_window"], temperature=DEFAULTS["temperature"],
                    soft=None):
    """TBDVLA.decode_chunk's arguments for the variants' options: decoding='mode' (within
    mode_window bins of the committed one), temperature > 0 (sampling from `generator`),
    soft=(steps, width) (the last `steps` frozen timesteps a prior of `width` bins)."""
    check(decoding in (None,) + DECODINGS, f"decoding={decoding!r} is not one of {DECODINGS}")
    check(type(mode_window) is int and mode_window >= 0,
          f"mode_window={mode_window!r} must be an int >= 0")
    check(isinstance(temperature, (int, float)) and 0 <= temperature < float("inf"),
          f"temperature={temperature!r} must be finite, >= 0")
    out = {"frozen": frozen}
    if decoding == "mode":
        centres = model.centres.float()
        out["read_out"] = lambda probs, bins: mode_expectation(probs, centres, mode_window, bins)
    elif decoding is not None:
        out["decoding"] = decoding
    if temperature > 0:
        out["commit"] = lambda p, masked, n: sampled_commit(p, masked, n, temperature, generator)
    if frozen is not None and frozen.shape[1] and soft is not None:
        N_b = model.cfg.N_b
        check(frozen.min() >= 0 and frozen.max() < N_b, f"frozen must be bins in [0, N_b={N_b})")
        hard, prior = soft_in_painting(frozen, soft, model.cfg.N_b, model.cfg.D_a)
        out.update(frozen=hard, prior=prior)
    return out
