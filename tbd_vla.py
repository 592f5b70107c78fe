"""TBD-VLA: Temporal Block Diffusion for Vision-Language-Action models, the method on tensors.

A chunk of H_p future actions is written as discrete tokens in K temporal blocks of m timesteps:
the blocks left to right, the tokens of a block in parallel by masked diffusion in n_d
confidence-ordered steps. Read it top to bottom as the paper's Sec. 4: tokens and the prompt (4.1),
the doubled layout and training (4.2), decoding (4.3), the network, the grounding part (this
toy's stand-in for a pre-trained VLM, off by default), and last TBDVLA, which puts them together.
policy.py puts LeRobot's runtime around it.
Imports: torch and the standard library.

Dimensions (the shape comments use them):
    N    batch                 H_p  timesteps per chunk     H_a  timesteps executed per chunk
    m    timesteps per block   K    blocks per chunk, H_p / m
    D_a  action dims           D_s  state dims              N_b  bins per dimension
    B    tokens per block, m * D_a, timestep-major: (t0,d0), (t0,d1), (t1,d0), ...
    V    visual tokens         P    prefix tokens (visual + prompt)
    L    training sequence, P + 2 * K * B                   T    tokens in one pass
    C    tokens in the KV cache                             d    model width     h  heads
A policy's inference delay, in environment steps, is `latency`, never L.
"""
import math
import re
import zlib
from dataclasses import asdict, dataclass, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class TBDConfig:
    """The model's arguments. Each field says whose it is: [paper] the paper's choice (its value
    where this one differs), [toy] what this toy needs and the paper does not say or has not,
    [variant] an option no default uses. The defaults are the measured Reach2D recipe but for
    the prompt: the grounding part is off here (the paper's prompt), and data/reach2d.py's
    MODEL_OPTIONS turn it on for the toy worlds."""
    # chunking
    H_p: int = 16              # [paper] timesteps per chunk
    m: int = 4                 # [paper] timesteps per block
    D_a: int = 2               # [paper] action dims (the robot's)
    D_s: int = 4               # [paper] state dims (the robot's)
    N_b: int = 64              # [paper: 512] bins per dimension
    n_d: int = 2               # [paper] denoising steps per block at inference
    H_a: int = 8               # [paper: 8-12] executed timesteps per chunk
    # decoding: 'expectation' [paper], 'argmax' [paper's ablation], 'mode' [variant]
    decoding: str = "expectation"
    mode_window: int = 3       # [variant] 'mode': the bins within this many of the committed one
    temperature: float = 0.0   # [variant] > 0: sample; 0: each token's most likely bin [paper]
    # inputs
    image_size: int = 32       # [toy] the vision encoder's square RGB input
    cameras: tuple = ()        # [toy] camera names, each with its own embedding; (): one camera
    vision_layers: int = 3     # [toy] stride-2 convs: (image_size / 2**vision_layers)**2 tokens
    max_text: int = 12         # [toy] instruction words, one token each
    words: tuple = ()          # [toy] the vocabulary; other words hash to unknown_buckets tokens
    unknown_buckets: int = 256  # [toy]
    # the grounding part [toy], all off: the paper's prompt
    ground_colours: tuple = ()    # "where is the <colour> target?"
    goal_query: bool = False      # "where is the named target?"
    goal_offset: bool = False     # the prompt also states (answer - agent) / 2
    agent_query: bool = False     # "where is the agent?": the offset's agent
    obstacle_query: bool = False  # "where is the obstacle?" (and its offset)
    ground_weight: float = 1.0    # the grounding loss's weight beside the action loss
    # transformer [toy]: a small stand-in for the VLM backbone
    d_model: int = 64
    n_layer: int = 3
    n_head: int = 4
    mlp_ratio: int = 4
    # forward process and loss
    mask_rule: str = "block"   # [toy; paper: 'token', t ~ U(0, 1) per token] one t per block
    p_full: float = 0.25       # [toy] 'block': probability that a block is fully masked
    p_full_first: float = 0.5  # [toy] 'block': a further probability that block 0 is
    target_sigma: float = 2.0  # [toy; paper: 0, one-hot] soft target width in bins

    def __post_init__(self):
        for f in fields(self):          # the types, once, for a config from JSON or a command line
            v = getattr(self, f.name)
            want = type(f.default)
            v = tuple(v) if want is tuple and isinstance(v, list) else v
            v = float(v) if want is float and type(v) is int else v
            if type(v) is not want:
                raise ValueError(f"invalid TBDConfig: {f.name} must be {want.__name__}, got {v!r}")
            setattr(self, f.name, v)
        problems = [msg for ok, msg in self.rules() if not ok]
        if problems:
            raise ValueError("invalid TBDConfig: " + "; ".join(problems))

    def rules(self):
        """(holds, message) for each constraint on the fields, one sentence each. A count below 1
        fails its own rule, and the rules that divide by it then hold vacuously."""
        counts = [f.name for f in fields(self)
                  if type(f.default) is int and f.name != "mode_window"]
        B = self.m * self.D_a
        reals = {k: getattr(self, k) for k in REALS}
        at_least_one = all(getattr(self, n) >= 1 for n in counts)
        return [(getattr(self, n) >= 1, f"{n}={getattr(self, n)} must be >= 1") for n in counts] + [
            (getattr(self, k) in v, f"{k}={getattr(self, k)!r} is not one of {v}")
            for k, v in CHOICES.items()] + [
            (not at_least_one or self.H_p % self.m == 0,
             f"H_p={self.H_p} is not divisible by m={self.m}"),
            (self.H_a <= self.H_p, f"H_a={self.H_a} must lie in [1, H_p={self.H_p}]"),
            (self.n_d <= B, f"n_d={self.n_d} must lie in [1, B={B}]"),
            (self.mode_window >= 0, f"mode_window={self.mode_window} must be >= 0"),
            (all(0 <= v < math.inf for v in reals.values()), f"{reals} must be finite, >= 0"),
            (not at_least_one or self.d_model % 8 == 0 and self.d_model % (2 * self.n_head) == 0,
             f"d_model={self.d_model} must be divisible by 8 (GroupNorm) and by 2*n_head"),
            (not at_least_one or self.image_size % 2 ** self.vision_layers == 0,
             "image_size must be divisible by 2**vision_layers"),
            (len(set(self.cameras)) == len(self.cameras)
             and all(type(n) is str and n for n in self.cameras),
             f"cameras={self.cameras} must be distinct non-empty names"),
            (self.goal_query or not self.goal_offset, "goal_offset=True needs goal_query=True"),
            (self.goal_query or not self.obstacle_query, "obstacle_query needs goal_query=True"),
            (self.goal_offset or not self.agent_query, "agent_query=True needs goal_offset=True"),
            (not self.goal_offset or self.D_s >= 2 or self.agent_query,
             f"goal_offset needs state[:, :2] to be the agent's position, but D_s={self.D_s}"),
        ]

    @classmethod
    def from_dict(cls, d):
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise ValueError(f"unknown TBDConfig keys {unknown}; valid keys: {valid}")
        return cls(**d)

    def to_dict(self):
        """Plain types only (tuples as lists), for JSON and weights_only checkpoints."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


DECODE_KEYS = ("n_d", "decoding", "mode_window", "temperature")   # one decode call may set these
CHOICES = {"decoding": ("expectation", "argmax", "mode"), "mask_rule": ("token", "block")}
REALS = ("temperature", "target_sigma", "p_full", "p_full_first")      # finite and >= 0


# ------------------------------------------------------------------------------------------------
# Tokens and the prompt (paper Sec. 4.1): MinMax to [-1, 1], N_b bins shared by state and actions.

def normalize(x, lo, hi):
    """Per-dimension MinMax to [-1, 1], clipped (never wrapped) outside the training range."""
    return (2 * (x - lo) / (hi - lo).clamp_min(1e-8) - 1).clamp(-1, 1)


def denormalize(u, lo, hi):
    return (u + 1) / 2 * (hi - lo) + lo


def to_bins(u, N_b):
    """[-1, 1] -> bin index in [0, N_b): N_b intervals of width 2 / N_b."""
    return ((u + 1) / 2 * N_b).floor().long().clamp(0, N_b - 1)


def bin_centres(N_b):
    """Exactly N_b interval centres (linspace(-1, 1, N_b) would give the edges)."""
    return -1 + (2 * torch.arange(N_b, dtype=torch.float32) + 1) / N_b


def prompt_layout(cfg):
    """The prefix as named spans {name: slice}, in order; P is the last stop. The one place that
    knows `[visual] State: {state} , Task: {instruction} , Actions: {placeholders}` (Sec. 4.1).
    One placeholder per block says how many action tokens follow. The grounding spans
    (colour_queries, goal_queries, answer) are empty unless that part is on."""
    V = max(1, len(cfg.cameras)) * (cfg.image_size // 2 ** cfg.vision_layers) ** 2
    asked = [cfg.goal_query, cfg.goal_query and cfg.agent_query,       # the target, the agent,
             cfg.goal_query and cfg.obstacle_query]                     # the obstacle
    offsets = [cfg.goal_offset, cfg.goal_offset and cfg.obstacle_query]  # from the agent to them
    n_q = 2 * sum(asked)                                                # x, y per query
    n_ans = n_q + 2 * sum(offsets)                                      # the answers, the offsets
    sizes = [("visual", V), ("colour_queries", 2 * len(cfg.ground_colours)), ("State:", 1),
             ("state", cfg.D_s), (", Task:", 2), ("task", cfg.max_text), ("goal_queries", n_q),
             ("answer", n_ans), (", Actions:", 2), ("placeholders", cfg.H_p // cfg.m)]
    spans = {}
    at = 0
    for name, n in sizes:
        spans[name] = slice(at, at + n)
        at += n
    return spans


def one_edit(a, b):
    """True when b is a with one letter dropped, added or changed, or two neighbours swapped."""
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    swapped = len(a) > i + 1 and a[i:i + 2] == b[i:i + 2][::-1] and a[i + 2:] == b[i + 2:]
    return a != b and (a[i + 1:] in (b[i:], b[i + 1:]) or a[i:] == b[i + 1:] or swapped)


class Tokenizer:
    """Vocabulary: [unknown-word buckets | prompt words + cfg.words | N_b bins |
    ABSENT MASK PAD PH | grounding queries]. Bin b is token bin0 + b."""
    PROMPT_WORDS = ("State:", ",", "Task:", "Actions:")

    def __init__(self, cfg):
        self.cfg = cfg
        self.spans = prompt_layout(cfg)
        self.words = list(self.PROMPT_WORDS) + [w for w in cfg.words if w not in self.PROMPT_WORDS]
        self.word_id = {w: cfg.unknown_buckets + i for i, w in enumerate(self.words)}
        self.bin0 = cfg.unknown_buckets + len(self.words)
        self.ABSENT = self.bin0 + cfg.N_b
        self.MASK = self.ABSENT + 1
        self.PAD = self.ABSENT + 2
        self.PH = self.ABSENT + 3                               # the action placeholder
        self.where0 = self.ABSENT + 4                           # x, y queries per colour
        self.goal0 = self.where0 + 2 * len(cfg.ground_colours)  # x, y per goal query
        q = self.spans["goal_queries"]
        self.vocab_size = self.goal0 + q.stop - q.start

    def bin_token(self, bins):
        return bins + self.bin0

    @staticmethod
    def words_of(text):
        """The words as encode_text reads them: lower case, no punctuation, "don't" one word."""
        return re.findall(r"[^\W_]+(?:'[^\W_]+)?", text.lower())

    def encode_text(self, text):
        """One token per word. A word one edit from exactly one known word of >= 3 letters reads
        as it (a typo); other unknown words share unknown_buckets tokens by crc32 (a hash that is
        the same in every process)."""
        ids = []
        for w in self.words_of(text):
            typo = [k for k in self.cfg.words if len(k) >= 3 and one_edit(k, w)]
            near = [w] if w in self.word_id else typo
            bucket = zlib.crc32(w.encode()) % self.cfg.unknown_buckets
            ids.append(self.word_id[near[0]] if len(near) == 1 else bucket)
        return ids

    def prompt_ids(self, state_bins, tasks, answer_bins=None):
        """Token ids [N, P - V] of the prompt, span by span. answer_bins [N, n_ans] fills the
        grounding answer; None leaves MASK there (not yet known)."""
        c = self.cfg
        w = self.word_id
        n_ans = self.spans["answer"].stop - self.spans["answer"].start
        answers = [[self.MASK] * n_ans] * len(tasks)
        if answer_bins is not None:
            answers = self.bin_token(answer_bins).tolist()
        rows = []
        for sb, task, ans in zip(state_bins.tolist(), tasks, answers):
            if not isinstance(task, str):            # "" is an instruction of no words
                raise ValueError(f"task must be a string, got {task!r}")
            text = self.encode_text(task)
            if len(text) > c.max_text:
                raise ValueError(f"instruction {task!r} is {len(text)} words, not 0..max_text="
                                 f"{c.max_text} (TBDConfig(max_text=...) sets the longest)")
            parts = {"colour_queries": list(range(self.where0, self.goal0)),
                     "State:": [w["State:"]], "state": [self.bin_token(b) for b in sb],
                     ", Task:": [w[","], w["Task:"]],
                     "task": text + [self.PAD] * (c.max_text - len(text)),
                     "goal_queries": list(range(self.goal0, self.vocab_size)), "answer": ans,
                     ", Actions:": [w[","], w["Actions:"]],
                     "placeholders": [self.PH] * (c.H_p // c.m)}
            rows.append([i for k in self.spans if k != "visual" for i in parts[k]])
        return torch.tensor(rows, dtype=torch.long, device=state_bins.device)


# ------------------------------------------------------------------------------------------------
# The doubled layout (paper Sec. 4.2, Fig. 2B): [prefix | clean stream | noisy stream].

def block_diffusion_mask(prefix_len, num_blocks, block_len):
    """Attention mask (L, L), True = may attend, over [prefix | K clean slots | K noisy slots]:
    - prefix -> prefix: causal, like the VLM backbone; the prefix sees no action slot
    - clean slot j -> prefix and clean slots <= j (bidirectional inside a slot)
    - noisy slot k -> prefix, clean slots <= k (anchor + x0[0..k-1]) and noisy slot k itself"""
    P = prefix_len
    KB = num_blocks * block_len
    i = torch.arange(P + 2 * KB)
    is_prefix = i < P
    is_clean = (i >= P) & (i < P + KB)
    is_noisy = i >= P + KB
    slot = torch.where(is_prefix, -1, ((i - P) % KB) // block_len)     # each index's slot
    q = i[:, None]
    k = i[None, :]
    causal = is_prefix[:, None] & is_prefix[None, :] & (k <= q)
    to_prefix = ~is_prefix[:, None] & is_prefix[None, :]
    to_clean = ~is_prefix[:, None] & is_clean[None, :] & (slot[None, :] <= slot[:, None])
    same_noisy = is_noisy[:, None] & is_noisy[None, :] & (slot[None, :] == slot[:, None])
    return causal | to_prefix | to_clean | same_noisy


def layout_positions(prefix_len, num_blocks, block_len):
    """RoPE positions (L,): clean and noisy slot k share P + k*B + j (see temporal_shift)."""
    KB = num_blocks * block_len
    clean = prefix_len + torch.arange(KB)
    return torch.cat([torch.arange(prefix_len), clean, clean])


def temporal_shift(x0, block_len, anchor_id):
    """The temporal-level token shift (paper Sec. 4.2): tokens [N, K*B] -> [N, K*B].
    Noisy block k must predict x0[k] from x0[0..k-1] alone, where the backbone's next-token view
    expects it. So the clean stream is [anchor | x0 without its last block], the anchor is a block
    of MASK (the chunk's BOS: "no action yet"), and clean and noisy slot k share positions: noisy
    slot k sees the blocks before it, at the positions of the block before it."""
    anchor = torch.full_like(x0[:, :block_len], anchor_id)
    return torch.cat([anchor, x0[:, :-block_len]], dim=1)


# ------------------------------------------------------------------------------------------------
# Training (paper Sec. 4.2): the forward process and the masked cross-entropy.

def uniform(shape, generator, device):
    """U(0, 1) draws from `generator` (on its own device, then moved), or torch's global RNG."""
    on = generator.device if generator is not None else device
    return torch.rand(*shape, generator=generator, device=on).to(device)


def mask_tokens(x0, block_len, mask_id, rule="block", p_full=0.25, p_full_first=0.5,
                generator=None):
    """Forward process (paper Eq. 1): mask token i of block k with probability t.
    x0 [N, K*B] -> (xt, masked) [N, K*B]. 'token': t_{k,i} ~ U(0, 1) per token, as the paper
    writes it. 'block': one t_k ~ U(0, 1) per block, and whole blocks fully masked with
    probability p_full (block 0: a further p_full_first), as inference starts every block."""
    N, KB = x0.shape
    K = KB // block_len
    if rule == "token":
        t = uniform((N, K, block_len), generator, x0.device)
    elif rule == "block":
        full = uniform((N, K, 1), generator, x0.device) < p_full
        full[:, 0] |= uniform((N, 1), generator, x0.device) < p_full_first
        t = torch.where(full, torch.ones(()), uniform((N, K, 1), generator, x0.device))
    else:
        raise ValueError(f"unknown mask rule {rule!r}")
    masked = uniform((N, K, block_len), generator, x0.device) < t
    masked = masked.view(N, KB)                                      # [N, K, B] -> [N, K*B]
    return torch.where(masked, torch.full_like(x0, mask_id), x0), masked


def soft_bin_targets(u, N_b, sigma):
    """Ordinal soft targets [..., N_b] for u [...] in [-1, 1]: the mass a Gaussian of width sigma
    bins puts on each bin, renormalized (HL-Gauss), since one-hot cross-entropy treats a near miss
    like a far one. sigma = 0 is the paper's one-hot target."""
    if sigma == 0:
        return F.one_hot(to_bins(u, N_b), N_b).float()
    x = (u.float().clamp(-1, 1) + 1) / 2 * N_b                 # in bin units: bin i is [i, i + 1)
    edges = torch.arange(N_b + 1, device=u.device, dtype=torch.float32)
    cdf = torch.special.ndtr((edges - x[..., None]) / sigma)   # [..., N_b + 1]
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)


def in_paint_prefix(masked, n_given, block_len):
    """Training-time real-time chunking: sample i's first n_given[i] tokens are given (unmasked,
    no loss) and the rest of their block fully masked, as at inference; n_given = 0 keeps a row.
    masked [N, K*B], n_given [N] -> [N, K*B]."""
    j = torch.arange(masked.shape[1], device=masked.device)[None]   # [1, K*B]
    n = n_given.to(masked.device)[:, None]                          # [N, 1]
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
    d = torch.arange(N_b, device=bins.device) - bins[..., None]      # [N, T, N_b]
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


def masked_cross_entropy(logits, target, masked, reduction="mean"):
    """The paper's loss: cross-entropy averaged over the masked tokens only (0, with a gradient,
    if none). logits [N, T, C]; target [N, T] ids or [N, T, C] probabilities; masked [N, T].
    reduction='none': each sample's mean over its own masked tokens, [N]."""
    ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), reduction="none")
    ce = ce.view(masked.shape) * masked                              # [N*T] -> [N, T]
    if reduction == "none":
        return ce.sum(1) / masked.sum(1).clamp_min(1)
    return ce.sum() / masked.sum().clamp_min(1)


# ------------------------------------------------------------------------------------------------
# Decoding (paper Sec. 4.3): confidence-ordered commits and expectation decoding.

def commit_count(remaining, steps_left):
    """Tokens to commit in this step: ceil(remaining / steps_left); the last step commits all."""
    return -(-remaining // steps_left)


def confidence_commit(probs, masked, n, temperature=0.0, generator=None):
    """Commit the n most confident masked tokens, confidence being the candidate bin's
    probability. The paper says "higher-logit": within a token the order is the same, and across
    tokens a probability compares on one scale, which raw logits do not.
    temperature > 0: the candidate is sampled from probs^(1 / temperature) (Gumbel-max).
    probs [N, B, N_b], masked [N, B] -> (commit [N, B] bool, candidate bins [N, B])."""
    if temperature > 0:
        u = uniform(probs.shape, generator, probs.device).clamp(1e-12, 1 - 1e-12)
        logp = probs.clamp_min(1e-30).log()
        bins = (logp / temperature - torch.log(-torch.log(u))).argmax(-1)
        conf = probs.gather(-1, bins[..., None])[..., 0]
    else:
        conf, bins = probs.max(-1)
    conf = conf.masked_fill(~masked, -float("inf"))
    top = conf.topk(n, dim=1).indices
    return torch.zeros_like(masked).scatter_(1, top, True) & masked, bins


def expectation_decode(probs, centres, window=None, around=None):
    """a = sum_x p(x) c(x) over the N_b bins (paper Sec. 4.3): probs [..., N_b] -> [...].
    With a window, over the bins within `window` of the bin `around` [...] (default: the argmax)
    only, renormalized, so two modes are never averaged; window = 0 is that bin's centre."""
    if window is not None:
        at = probs.argmax(-1, keepdim=True) if around is None else around[..., None]
        near = (torch.arange(probs.shape[-1], device=probs.device) - at).abs() <= window
        local = probs * near
        mass = local.sum(-1, keepdim=True)          # 0 only if the window holds no mass
        probs = torch.where(mass > 0, local / mass.clamp_min(1e-30),
                            F.one_hot(at[..., 0], probs.shape[-1]).to(probs.dtype))
    return probs @ centres


class KVCache:
    """The prefix KV cache (paper Sec. 4.3): per layer the keys and values [N, h, C, hd] of the
    tokens run so far (None while empty), and `idx`, their C layout indices.
    Write-ahead, here and only here: decode_chunk stages a token the cache still lacks (the
    prefix, a committed block); the next denoising pass takes what is staged, runs it ahead of
    its query and writes it, so no pass is spent on writing alone and a query never enters."""

    def __init__(self, n_layer):
        self.k = [None] * n_layer
        self.v = [None] * n_layer
        self.idx = []
        self.staged_idx = []
        self.staged_x = []

    def stage(self, idx, x):
        """Tokens at layout indices idx, embeddings x [N, len(idx), d], for the next pass."""
        self.staged_idx = self.staged_idx + idx
        self.staged_x = self.staged_x + [x]

    def take_staged(self):
        """(layout indices, a list of their embeddings [N, n, d]) of the staged, now unstaged."""
        idx = self.staged_idx
        x = self.staged_x
        self.staged_idx = []
        self.staged_x = []
        return idx, x


# ------------------------------------------------------------------------------------------------
# The network: a conv stem, a pre-norm transformer with RoPE and the explicit boolean mask.

def bin_embedding_init(N_b, d, std=0.02):
    """Initial bin embeddings [N_b, d]: Fourier features of the bin centre, so that neighbouring
    (ordered) bins start out alike and a hidden state near bin x raises its neighbours too."""
    freq = torch.logspace(0, math.log10(N_b / 4), d // 2) * math.pi / 2
    ang = bin_centres(N_b)[:, None] * freq[None]                         # [N_b, d/2]
    return torch.cat([ang.cos(), ang.sin()], 1) * std * math.sqrt(2)     # norm std * sqrt(d)


def rope_angles(pos, hd):
    """(cos, sin), each [T, 1, hd], of the rotary embedding at positions pos [T]. Both halves of
    the head share the angles and sin carries the sign, so rope is whole-tensor multiplies."""
    freq = 1.0 / (10000 ** (torch.arange(0, hd, 2, device=pos.device, dtype=torch.float32) / hd))
    ang = pos.to(torch.float32)[:, None] * freq[None]                   # [T, hd/2]
    cos = ang.cos()
    sin = ang.sin()
    return torch.cat([cos, cos], 1)[:, None], torch.cat([-sin, sin], 1)[:, None]


def rope(x, rot):
    """Rotate x [N, T, h, hd] by rot = (cos, sin) from rope_angles (the rotate-half form)."""
    cos, sin = (r.to(x.dtype) for r in rot)
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([x2, x1], dim=-1) * sin


class Attention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.h = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)

    def forward(self, x, rot, mask, cache=None, layer=0, n_write=0, out=None):
        """x [N, T, d]; mask [T, C + T] over (cached keys, new keys). With a cache, the first
        n_write tokens' keys and values are appended to it. out: the rows that are queries."""
        N, T, d = x.shape
        q, k, v = self.qkv(x).view(N, T, 3, self.h, d // self.h).unbind(2)   # [N, T, h, hd]
        rot_q = rot
        if out is not None:
            q = q[:, out]
            mask = mask[out]
            rot_q = (rot[0][out], rot[1][out])
        q = rope(q, rot_q).transpose(1, 2)                         # -> [N, h, T, hd]
        k = rope(k, rot).transpose(1, 2)
        v = v.transpose(1, 2)
        if cache is not None and cache.k[layer] is not None:       # cached keys come first
            k = torch.cat([cache.k[layer], k], 2)
            v = torch.cat([cache.v[layer], v], 2)
        if cache is not None and n_write:
            C = k.shape[2] - T
            cache.k[layer] = k[:, :, :C + n_write]
            cache.v[layer] = v[:, :, :C + n_write]
        if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):   # its bf16 backward is
            with torch.autocast("cpu", enabled=False):                    # slow on a CPU: fp32
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(N, q.shape[2], d))   # -> [N, T, d]


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.n1 = nn.RMSNorm(cfg.d_model)
        self.n2 = nn.RMSNorm(cfg.d_model)
        self.attn = Attention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model), nn.GELU(),
                                 nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model))

    def forward(self, x, rot, mask, cache=None, layer=0, n_write=0, out=None):
        """x [N, T, d] -> [N, T, d], or [N, len(out), d]: only the rows `out` go on."""
        res = x if out is None else x[:, out]
        x = res + self.attn(self.n1(x), rot, mask, cache, layer, n_write, out)
        return x + self.mlp(self.n2(x))


class VisionEncoder(nn.Module):
    """Stride-2 convs over RGB and two coordinate channels; each cell of the last map is a visual
    token. The input is centred per image and channel, and GroupNorm keeps small objects from
    drowning in the background."""

    def __init__(self, cfg):
        super().__init__()
        widths = [min(32 * 2 ** i, cfg.d_model) for i in range(cfg.vision_layers - 1)]
        chans = [5] + widths + [cfg.d_model]
        layers = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GroupNorm(8, b), nn.GELU()]
        self.net = nn.Sequential(*layers[:-2])
        g = torch.linspace(-1, 1, cfg.image_size)
        self.register_buffer("coords", torch.stack(torch.meshgrid(g, g, indexing="ij")), False)

    def forward(self, x):
        """x [N, 3, S, S] in [0, 1] -> visual tokens [N, (S / 2**vision_layers)**2, d]."""
        x = x.to(self.coords.dtype)
        x = (x - x.mean((2, 3), keepdim=True)) * 4
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        return self.net(x).flatten(2).transpose(1, 2)          # [N, d, h', w'] -> [N, V, d]


# ------------------------------------------------------------------------------------------------
# The grounding part: not in the paper, on in both toy worlds. A VLM backbone comes pre-trained to
# say where things are and this toy's small network does not, so the prompt asks "where is the
# <colour> target?" (read from the image alone) and "where is the named target / the agent / the
# obstacle?", whose answer (and the offsets target - agent, obstacle - agent) the model writes into
# the prompt before the actions, which then read an answer instead of re-deriving it. Without it
# the toy rarely reaches the named target (docs/results.md). TBDVLA reaches it at three steps:
# the answer in the prompt (embed_prefix: answer_bins), the loss (goal_label, grounding_loss) and
# decoding (ground).

def answer_bins(model, goal, state):
    """Bins [N, n_ans] of the answer to the goal queries, goal [N, n_q] (the target's x y, then
    the agent's, the obstacle's), quantized as at inference; then (goal_offset) (target - agent)
    / 2 and (obstacle - agent) / 2, the agent being its answer (agent_query) or state[:2]."""
    c = model.cfg
    goal = model.centres[to_bins(goal.to(state.device).float().clamp(-1, 1), c.N_b)]
    agent = goal[:, 2:4] if c.agent_query else state[:, :2].float()
    offsets = [goal[:, :2]] + ([goal[:, -2:]] if c.obstacle_query else [])
    parts = [goal] + ([(xy - agent) / 2 for xy in offsets] if c.goal_offset else [])
    return to_bins(torch.cat(parts, 1).clamp(-1, 1), c.N_b)


def goal_label(model, labels):
    """The goal queries' label [N, n_q]: labels['ground.goal'] (then .agent, .obstacle), or None."""
    c = model.cfg
    keys = [k for k, on in (("ground.goal", c.goal_query), ("ground.agent", c.agent_query),
                            ("ground.obstacle", c.obstacle_query)) if on]
    for key in keys:
        if key not in labels:
            raise ValueError(f"goal_query / agent_query / obstacle_query need the grounding label "
                             f"{key!r} (where the named target / the agent / the obstacle is); "
                             "without it train with goal_query=False")
    return torch.cat([labels[k] for k in keys], 1) if keys else None


def grounding_loss(model, h, labels, goal, reduction="mean"):
    """Cross-entropy of the queries' answers from their hidden states h [N, G + n_q, d] (colour
    queries, then goal queries) against soft targets; a colour not in the scene is ABSENT. None
    when the labels hold nothing the model asks for."""
    c = model.cfg
    G = 2 * len(c.ground_colours)
    pairs = []                                                          # (logits, target)
    if c.ground_colours and "ground.xy" in labels:
        tokens = F.pad(model.bin_tokens, (0, 1), value=model.tok.ABSENT)
        g = model.bin_logits(h[:, :G], tokens)                          # [N, G, N_b + 1]
        xy = soft_bin_targets(labels["ground.xy"].flatten(1), c.N_b, c.target_sigma)
        present = labels["ground.present"].bool().repeat_interleave(2, 1)[..., None]  # [N, G, 1]
        absent = F.one_hot(torch.tensor(c.N_b, device=g.device), c.N_b + 1).float()
        pairs.append((g, torch.where(present, F.pad(xy, (0, 1)), absent)))
    if c.goal_query:
        g = model.bin_logits(h[:, G:])                                  # [N, n_q, N_b]
        pairs.append((g, soft_bin_targets(goal.to(g.device).float(), c.N_b, c.target_sigma)))
    if not pairs:
        return None
    if reduction == "none":                                 # each sample's mean over its queries
        return sum(F.cross_entropy(g.transpose(1, 2), t.transpose(1, 2), reduction="none").mean(1)
                   for g, t in pairs)
    return sum(F.cross_entropy(g.flatten(0, 1), t.flatten(0, 1)) for g, t in pairs)


def ground(model, prefix, state, goal=None, cache=None):
    """At inference (goal_query): one causal pass over the prefix up to the answer (written to
    the cache) answers the goal queries with argmax bins, or `goal` [N, n_q] does (an oracle);
    the answer goes into the prompt. -> (prefix [N, P, d], answer in [-1, 1] or None, passes)."""
    if not model.cfg.goal_query:
        return prefix, None, 0
    A = model.spans["answer"].start
    passes = 0
    if goal is None:
        queries = model.spans["goal_queries"]
        h = model.forward(prefix[:, :A], list(range(A)), cache, A, out=queries)
        goal_bins = model.bin_logits(h).argmax(-1)                      # [N, n_q]
        passes = 1
    else:
        goal_bins = to_bins(goal.to(prefix.device).float().clamp(-1, 1), model.cfg.N_b)
    answer = answer_bins(model, model.centres[goal_bins], state)
    rest = prefix[:, model.spans["answer"].stop:]
    prefix = torch.cat([prefix[:, :A], model.embed(model.tok.bin_token(answer)), rest], 1)
    return prefix, model.centres[goal_bins], passes


# ------------------------------------------------------------------------------------------------
# The model: the layout's buffers, the network, training (Sec. 4.2) and decoding (Sec. 4.3).

class TBDVLA(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.tok = Tokenizer(cfg)
        self.B = cfg.m * cfg.D_a
        self.K = cfg.H_p // cfg.m
        self.spans = self.tok.spans
        self.P = self.spans["placeholders"].stop
        self.L = self.P + 2 * self.K * self.B
        self.vision = VisionEncoder(cfg)             # shared by the cameras
        self.embed = nn.Embedding(self.tok.vocab_size, cfg.d_model)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.norm = nn.RMSNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, self.tok.vocab_size, bias=False)
        self.apply(self._init)
        if cfg.cameras:                              # which camera a visual token comes from
            self.camera = nn.Parameter(torch.randn(len(cfg.cameras), cfg.d_model) * 0.02)
        self.head.weight = self.embed.weight         # tied: reading a bin and writing it agree
        bins = self.tok.bin_token(torch.arange(cfg.N_b))
        with torch.no_grad():
            self.embed.weight[bins] = bin_embedding_init(cfg.N_b, cfg.d_model)
        for name, n in (("state", cfg.D_s), ("action", cfg.D_a)):    # set_stats
            self.register_buffer(f"{name}_lo", torch.full((n,), -1.0))
            self.register_buffer(f"{name}_hi", torch.full((n,), 1.0))
        self.register_buffer("stats_set", torch.tensor(False))
        self.register_buffer("attn_mask", block_diffusion_mask(self.P, self.K, self.B), False)
        self.register_buffer("pos", layout_positions(self.P, self.K, self.B), False)
        self.register_buffer("centres", bin_centres(cfg.N_b), False)
        self.register_buffer("bin_tokens", bins, False)
        # the rows a loss reads: the grounding queries (if any), then the noisy stream
        rows = [i for n in ("colour_queries", "goal_queries") for i in range(self.L)[self.spans[n]]]
        self.n_queries = len(rows)
        rows += list(range(self.L - self.K * self.B, self.L))
        self.register_buffer("loss_rows", torch.tensor(rows), False)

    @staticmethod
    def _init(mod):
        if isinstance(mod, (nn.Linear, nn.Embedding)):
            nn.init.normal_(mod.weight, std=0.02)
            if getattr(mod, "bias", None) is not None:
                nn.init.zeros_(mod.bias)

    def set_stats(self, state_lo, state_hi, action_lo, action_hi):
        """The MinMax ranges of tokenization, per dimension; they travel in the checkpoint."""
        given = {"state_lo": state_lo, "state_hi": state_hi,
                 "action_lo": action_lo, "action_hi": action_hi}
        for name, v in given.items():
            v = torch.as_tensor(v, dtype=torch.float32)
            buf = getattr(self, name)
            if v.shape != buf.shape or not torch.isfinite(v).all():
                raise ValueError(f"stats {name} must be finite, shape {list(buf.shape)}; "
                                 f"got {v.tolist()}")
            buf.copy_(v)
        if (self.state_lo > self.state_hi).any() or (self.action_lo > self.action_hi).any():
            raise ValueError("stats: a min exceeds its max")
        self.stats_set.fill_(True)

    def bin_logits(self, h, tokens=None):
        """fp32 logits over `tokens` (default: the N_b bins in order) of hidden states [..., d]."""
        logits = F.linear(h, self.head.weight[self.bin_tokens if tokens is None else tokens])
        return logits.float()

    def slot(self, k, noisy=False):
        """Layout indices of block slot k of the clean stream (noisy=True: the noisy stream)."""
        start = self.P + (self.K * noisy + k) * self.B
        return list(range(start, start + self.B))

    def embed_prefix(self, images, state, tasks, goal=None):
        """Prefix embeddings [N, P, d]: each camera's visual tokens (plus its embedding), then the
        prompt. images: one float [N, 3, S, S] in [0, 1] per camera; state [N, D_s]; N tasks.
        goal [N, n_q] in [-1, 1] fills the grounding answer; None leaves MASK there."""
        c = self.cfg
        want = (len(tasks), 3, c.image_size, c.image_size)
        ok = [x.shape == want and x.is_floating_point() for x in images]
        if len(images) != max(1, len(c.cameras)) or not all(ok):
            raise ValueError(f"images must be one float {list(want)} per camera {c.cameras}, "
                             f"got {[(x.dtype, list(x.shape)) for x in images]}")
        if state.shape != (len(tasks), c.D_s) or not torch.isfinite(state).all():
            raise ValueError(f"observation.state must be finite [N={len(tasks)}, D_s={c.D_s}], "
                             f"got {list(state.shape)} (NaN or inf?)")
        visual = [self.vision(x) + (self.camera[i] if c.cameras else 0)
                  for i, x in enumerate(images)]
        state_bins = to_bins(normalize(state.float(), self.state_lo, self.state_hi), c.N_b)
        answers = None if goal is None or not c.goal_query else answer_bins(self, goal, state)
        prompt = self.embed(self.tok.prompt_ids(state_bins, tasks, answers))
        return torch.cat(visual + [prompt], 1)

    def forward(self, x, idx=None, cache=None, n_write=0, out=None):
        """Hidden states [N, T, d] of the layout tokens idx (default: all L), embeddings x
        [N, T, d], attending to the cache and to each other by block_diffusion_mask. With a
        cache, the first n_write tokens are written to it. out: the rows to return; the last
        layer runs only those."""
        idx = list(range(x.shape[1])) if idx is None else idx
        keys = (cache.idx if cache is not None else []) + idx
        rot = rope_angles(self.pos[idx], self.cfg.d_model // self.cfg.n_head)
        mask = self.attn_mask[idx][:, keys]                              # [T, C + T]
        for i, layer in enumerate(self.blocks):
            last = i == len(self.blocks) - 1
            x = layer(x, rot, mask, cache, i, n_write, out if last else None)
        if cache is not None and n_write:
            cache.idx = cache.idx + idx[:n_write]
        return self.norm(x)

    # ---- training (paper Sec. 4.2) ----------------------------------------------------------
    def action_tokens(self, action, is_pad=None):
        """action [N, H_p, D_a] -> (u [N, K*B] in [-1, 1], tokens x0 [N, K*B], pad [N, K*B]).
        is_pad [N, H_p] (LeRobot's action_is_pad) marks steps past the episode's end: MASK there,
        and no loss; pad is None without it."""
        c = self.cfg
        if action.ndim != 3 or action.shape[1:] != (c.H_p, c.D_a):
            raise ValueError(f"action must be [N, H_p={c.H_p}, D_a={c.D_a}], "
                             f"got {list(action.shape)}")
        if is_pad is not None:
            if is_pad.dtype != torch.bool or is_pad.shape != action.shape[:2]:
                raise ValueError(f"action_is_pad must be bool [N, H_p={c.H_p}], "
                                 f"got {is_pad.dtype} {list(is_pad.shape)}")
            action = action.masked_fill(is_pad[..., None], 0.0)   # never an input or a label
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf")
        u = normalize(action, self.action_lo, self.action_hi)
        u = u.reshape(action.shape[0], -1)                       # [N, H_p, D_a] -> [N, K*B]
        x0 = self.tok.bin_token(to_bins(u, c.N_b))
        if is_pad is None:
            return u, x0, None
        pad = is_pad.to(x0.device).repeat_interleave(c.D_a, 1)   # [N, H_p] -> [N, K*B]
        return u, x0.masked_fill(pad, self.tok.MASK), pad

    def loss(self, images, state, tasks, action, is_pad=None, given=None, labels=None,
             generator=None, reduction="mean"):
        """Masked block-diffusion training over the doubled layout, all K blocks in one pass
        (Sec. 4.2). given [N]: training-time RTC, sample i's first given[i] timesteps are given.
        labels: the grounding part's ('ground.*'). reduction='none': per sample, [N]."""
        c = self.cfg
        MASK = self.tok.MASK
        labels = labels or {}
        u, x0, pad = self.action_tokens(action, is_pad)
        goal = goal_label(self, labels)
        noisy, masked = mask_tokens(x0, self.B, MASK, c.mask_rule, c.p_full, c.p_full_first,
                                    generator)
        if given is not None:
            masked = in_paint_prefix(masked, given * c.D_a, self.B)
            noisy = torch.where(masked, MASK, x0)
        if pad is not None:
            masked = masked & ~pad
        clean = temporal_shift(x0, self.B, MASK)
        prefix = self.embed_prefix(images, state, tasks, goal)
        x = torch.cat([prefix, self.embed(clean), self.embed(noisy)], 1)      # [N, L, d]
        h = self.forward(x, out=self.loss_rows)                              # [N, rows, d]
        out = self.action_loss(h[:, self.n_queries:], u, masked, reduction)
        ground = grounding_loss(self, h[:, :self.n_queries], labels, goal, reduction)
        if ground is not None:                                       # None: the paper's prompt
            out["ground_loss"] = ground
            out["loss"] = out["loss"] + c.ground_weight * ground
        return out

    def action_loss(self, h, u, masked, reduction="mean"):
        """Eq. 1's masked cross-entropy on the noisy stream's hidden states h [N, K*B, d], against
        soft targets of the actions u [N, K*B] (one-hot, the paper's, at target_sigma=0), over the
        masked tokens; and each block's, for the log."""
        target = soft_bin_targets(u, self.cfg.N_b, self.cfg.target_sigma)   # [N, K*B, N_b]
        logits = self.bin_logits(h)                                         # [N, K*B, N_b]
        loss = masked_cross_entropy(logits, target, masked, reduction)
        with torch.no_grad():
            per_block = [masked_cross_entropy(logits[:, b], target[:, b], masked[:, b])
                         for b in map(self.blk, range(self.K))]
        return {"loss": loss, "action_loss": loss, "block_loss": torch.stack(per_block)}

    # ---- inference (paper Sec. 4.3) ---------------------------------------------------------
    @torch.no_grad()
    def decode_chunk(self, images, state, tasks, horizon=None, frozen=None, soft=None,
                     goal=None, generator=None, use_cache=True, **options):
        """The first `horizon` timesteps of a chunk (Sec. 4.3): only the K_exec = ceil(horizon/m)
        blocks needed, left to right, each from all-MASK in n_d passes. frozen [N, F]: the first
        F tokens' bins, never re-predicted (hard in-painting). soft=(steps, width): the last
        `steps` timesteps of them a prior of `width` bins instead (soft in-painting).
        goal [N, n_q]: an oracle's grounding answer. use_cache=False recomputes everything every
        pass (the reference).
        -> dict(actions [N, K_exec*m, D_a], tokens (bins), probs at commit, passes, trace, ...)"""
        unknown = sorted(set(options) - set(DECODE_KEYS))
        if unknown:
            raise ValueError(f"unknown decoding options {unknown}; valid: {list(DECODE_KEYS)}")
        c = replace(self.cfg, **{k: v for k, v in options.items() if v is not None})
        horizon = c.H_a if horizon is None else horizon
        if not 1 <= horizon <= c.H_p:
            raise ValueError(f"horizon={horizon} must lie in [1, H_p={c.H_p}]")
        prefix = self.embed_prefix(images, state, tasks)
        bins, probs, prior = self.empty_chunk(len(tasks), -(-horizon // c.m), frozen, soft,
                                              prefix.device)
        cache = KVCache(len(self.blocks)) if use_cache else None
        prefix, goal, grounding_passes = ground(self, prefix, state, goal, cache)
        if cache is not None:            # the prefix past the grounding pass's, and the anchor
            C = len(cache.idx)
            cache.stage(list(range(C, self.P)), prefix[:, C:])
            cache.stage(self.slot(0), self.embed(torch.full_like(bins[:, :self.B], self.tok.MASK)))
        trace = []
        chunk = {"bins": bins, "probs": probs, "prior": prior, "trace": trace}
        K_exec = bins.shape[1] // self.B
        for k in range(K_exec):
            self.decode_block(k, chunk, prefix, cache, c, generator)
            if cache is not None and k + 1 < K_exec:           # block k becomes clean slot k+1
                cache.stage(self.slot(k + 1), self.embed(self.tok.bin_token(bins[:, self.blk(k)])))
        return {"actions": self.read_out(probs, bins, c), "tokens": bins, "probs": probs,
                "passes": len(trace), "grounding_passes": grounding_passes, "goal": goal,
                "trace": trace}

    def blk(self, k):
        """Block k's tokens in a chunk's K*B."""
        return slice(k * self.B, (k + 1) * self.B)

    def empty_chunk(self, N, K_exec, frozen, soft, device):
        """bins [N, K_exec*B] (-1: masked), probs [N, K_exec*B, N_b] and the soft in-painting
        log-prior [N, K_exec*B, N_b] or None; frozen [N, F] gives the first F tokens, one-hot (hard
        in-painting), but for the last soft[0] timesteps, which get the prior instead."""
        bins = torch.full((N, K_exec * self.B), -1, dtype=torch.long, device=device)
        probs = torch.zeros(N, K_exec * self.B, self.cfg.N_b, device=device)
        if frozen is None or frozen.shape[1] == 0:
            return bins, probs, None
        F_ = frozen.shape[1]
        in_range = frozen.min() >= 0 and frozen.max() < self.cfg.N_b
        if frozen.shape[0] != N or F_ % self.cfg.D_a or F_ > K_exec * self.B or not in_range:
            raise ValueError(f"frozen must be [N={N}, F] bins in [0, N_b), F a multiple of D_a "
                             f"and <= {K_exec * self.B}")
        hard, prior = soft_in_painting(frozen, soft, self.cfg.N_b, self.cfg.D_a)
        bins[:, :hard.shape[1]] = hard
        probs[:, :hard.shape[1]] = F.one_hot(hard, self.cfg.N_b).float()
        if prior is not None:                                  # [N, F, N_b] -> [N, K_exec*B, N_b]
            prior = F.pad(prior, (0, 0, 0, bins.shape[1] - F_))
        return bins, probs, prior

    def decode_block(self, k, chunk, prefix, cache, c, generator):
        """Block k in c.n_d passes, each committing the most confident ceil(remaining / steps
        left) masked tokens. A fully frozen block costs no pass. chunk (empty_chunk's, filled in
        place): bins [N, K_exec*B] (-1: masked), probs [N, K_exec*B, N_b] at commit, the soft
        in-painting log-prior [N, K_exec*B, N_b] or None, and the trace, a dict per pass."""
        bins = chunk["bins"]
        probs = chunk["probs"]
        prior = chunk["prior"]
        blk = self.blk(k)
        for s in range(c.n_d):
            masked = bins[:, blk] < 0                                         # [N, B]
            remaining = int(masked[0].sum())
            if remaining == 0:
                return
            ids = torch.where(masked, self.tok.MASK, self.tok.bin_token(bins[:, blk]))
            logits = self.denoise_pass(self.embed(ids), k, prefix, bins, cache)   # [N, B, N_b]
            p = (logits if prior is None else logits + prior[:, blk]).softmax(-1)
            n = commit_count(remaining, c.n_d - s)
            commit, best = confidence_commit(p, masked, n, c.temperature, generator)
            bins[:, blk] = torch.where(commit, best, bins[:, blk])
            probs[:, blk] = torch.where(commit[..., None], p, probs[:, blk])
            chunk["trace"].append({"block": k, "step": s, "tokens": bins.clone(),
                                   "logits": logits})

    def denoise_pass(self, query, k, prefix, bins, cache):
        """Logits [N, B, N_b] of noisy block k's query [N, B, d]: through the cache (carrying the
        staged tokens), or recomputing [prefix | anchor, committed blocks < k | query]."""
        idx = self.slot(k, noisy=True)
        rows = slice(-self.B, None)                                # only the query's rows
        if cache is not None:
            staged_idx, staged_x = cache.take_staged()
            x = torch.cat(staged_x + [query], 1)
            return self.bin_logits(self.forward(x, staged_idx + idx, cache, len(staged_idx),
                                                out=rows))
        ids = self.tok.bin_token(bins[:, :(k + 1) * self.B])
        clean = self.embed(temporal_shift(ids, self.B, self.tok.MASK))
        idx = list(range(self.P + (k + 1) * self.B)) + idx
        return self.bin_logits(self.forward(torch.cat([prefix, clean, query], 1), idx, out=rows))

    def read_out(self, probs, bins, c):
        """Tokens -> actions [N, K_exec*m, D_a]: the expectation (paper), the committed bin's
        centre ('argmax') or the expectation near it ('mode': a sampled token's action stays in
        its mode)."""
        window = {"expectation": None, "argmax": 0, "mode": c.mode_window}[c.decoding]
        u = expectation_decode(probs, self.centres.float(), window, bins)       # [N, K_exec*B]
        u = u.view(u.shape[0], -1, c.D_a)                                  # -> [N, K_exec*m, D_a]
        return denormalize(u, self.action_lo, self.action_hi)
