"""Research variants: options of decoding and training that no default uses, measured in
docs/results.md. Each overrides one step of tbd_vla.TBDVLA:

    mode-local decoding   decoding='mode'      read_out: the expectation near the committed bin only
    sampling              temperature > 0      commit: the candidate bin is drawn, not the argmax
    soft in-painting      soft=(steps, width)  empty_chunk, token_probs: a prior, not a freeze
    training-time RTC     'action.prefix_steps' forward_process: a given prefix, as at inference

This file's TBDConfig and TBDVLA are tbd_grounding.py's (the project's model: the method, the
grounding part, these variants); with every option at its default they are the same numbers.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

import tbd_grounding
from tbd_vla import denormalize, uniform


@dataclass
class TBDConfig(tbd_grounding.TBDConfig):
    """tbd_grounding.TBDConfig and the variants' fields [variant]; decoding may also be 'mode'."""
    mode_window: int = 3       # 'mode': the bins within this many of the committed one
    temperature: float = 0.0   # > 0: sample; 0: each token's most likely bin (the paper's)

    choices = {**tbd_grounding.TBDConfig.choices, "decoding": ("expectation", "argmax", "mode")}

    def rules(self):
        return super().rules() + [
            (self.mode_window >= 0, f"mode_window={self.mode_window} must be >= 0"),
            (0 <= self.temperature < math.inf,
             f"temperature={self.temperature} must be finite, >= 0"),
        ]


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


class TBDVLA(tbd_grounding.TBDVLA):
    """tbd_grounding.TBDVLA with the four variants. decode_chunk also takes mode_window,
    temperature (sampling from `generator`) and soft=(steps, width): the last `steps` frozen
    timesteps a prior of `width` bins instead (soft in-painting). loss reads
    labels['action.prefix_steps'] [N]: sample i's first timesteps given (training-time RTC)."""
    config_class = TBDConfig
    decode_keys = tbd_grounding.TBDVLA.decode_keys + ("mode_window", "temperature", "soft")

    def forward_process(self, x0, labels, generator):
        noisy, masked = super().forward_process(x0, labels, generator)
        given = labels.get("action.prefix_steps")
        if given is None:
            return noisy, masked
        masked = in_paint_prefix(masked, given * self.cfg.D_a, self.B)
        return torch.where(masked, self.tok.MASK, x0), masked

    def empty_chunk(self, N, K_exec, frozen, options, device):
        chunk = super().empty_chunk(N, K_exec, frozen, options, device)
        if frozen is None or frozen.shape[1] == 0 or options.get("soft") is None:
            return chunk
        hard, prior = soft_in_painting(frozen, options["soft"], self.cfg.N_b, self.cfg.D_a)
        chunk["bins"][:, hard.shape[1]:frozen.shape[1]] = -1  # decoded again, under the prior
        chunk["probs"][:, hard.shape[1]:frozen.shape[1]] = 0
        # [N, F, N_b] -> [N, K_exec*B, N_b]
        chunk["prior"] = F.pad(prior, (0, 0, 0, chunk["bins"].shape[1] - frozen.shape[1]))
        return chunk

    def token_probs(self, logits, chunk, blk):
        prior = chunk.get("prior")
        return (logits if prior is None else logits + prior[:, blk]).softmax(-1)

    def commit(self, probs, masked, n, c, generator):
        if c.temperature > 0:
            return sampled_commit(probs, masked, n, c.temperature, generator)
        return super().commit(probs, masked, n, c, generator)

    def read_out(self, probs, bins, c):
        if c.decoding != "mode":
            return super().read_out(probs, bins, c)
        u = mode_expectation(probs, self.centres.float(), c.mode_window, bins)  # [N, K_exec*B]
        u = u.view(u.shape[0], -1, c.D_a)  # -> [N, K_exec*m, D_a]
        return denormalize(u, self.action_lo, self.action_hi)
