"""TBD-VLA: Temporal Block Diffusion for Vision-Language-Action models, in one file.

A policy reads an image, a state and an instruction, and writes a chunk of H_p future actions as discrete
tokens in K temporal blocks of m timesteps: the blocks left to right (temporal autoregression), the tokens
of a block in parallel by masked discrete diffusion in n_d confidence-ordered steps (paper Sec. 3-4).
TBDConfig() is the paper's model, prompt and decoder. Read in this order: tokenization and the prompt, the
doubled layout (block_diffusion_mask, temporal_shift), training (mask_tokens, TBDVLA.loss), decoding
(confidence_commit, expectation_decode, TBDVLA.decode_chunk), the policy (TBDPolicy: action queue and
real-time chunking). The optional grounding part (the toy world turns it on) comes last, fenced.

Dimension legend (used in every shape comment):
    N    batch;  H_p  timesteps per chunk;  H_a  timesteps executed per chunk
    m    timesteps per block;  K = H_p / m  blocks per chunk;  D_a  action dims;  D_s  state dims
    B    tokens per block = m * D_a   (timestep-major: (t0,d0), (t0,d1), (t1,d0), ...)
    N_b  bins per dimension, shared by state and actions
    V    visual tokens;  P  prefix tokens (visual + prompt, see prompt_layout)
    L    training sequence length = P + 2 * K * B   (the doubled layout)
    T    tokens in one inference pass;  C  tokens held in the KV cache;  d  model width;  h  heads
A policy's inference delay (in steps) is `latency`, never L. Imports only torch and the standard library.
"""
import math
import re
import zlib
from dataclasses import asdict, dataclass, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

# the decoder's options, which decode_chunk and TBDPolicy also take per call
DECODE_KEYS = ("n_d", "decoding", "mode_window", "temperature", "commit_noise", "first_commit")


@dataclass
class TBDConfig:
    # chunking (paper Table "Shared hyperparameters": H_p=16, m=4, n_d=2)
    H_p: int = 16              # timesteps per chunk
    m: int = 4                 # timesteps per block
    D_a: int = 2               # action dims
    D_s: int = 4               # state dims
    N_b: int = 64              # bins per dimension (paper: 512; 64 suffices for the toy world)
    n_d: int = 2               # denoising steps per block at inference
    H_a: int = 8               # executed timesteps per chunk (paper: 8-12)
    # decoding: 'expectation' (paper), 'argmax' or 'mode' (the expectation near the committed bin)
    decoding: str = "expectation"
    mode_window: int = 3       # 'mode': bins within this many of the committed bin
    temperature: float = 0.0   # 0: commit each token's most likely bin (paper); > 0: sample the bin
    commit_noise: float = 0.0  # > 0: Gumbel noise on the log confidence that orders commits (MaskGIT)
    first_commit: int = 0      # > 0: a block's first step commits only this many tokens
    # inputs
    image_size: int = 32       # the model's square RGB input; other sizes are resized (prepare_image)
    cameras: tuple = ()        # names read from observation.images.<name>; () = observation.image
    vision_layers: int = 3     # stride-2 convs: V = (image_size / 2**vision_layers)**2 visual tokens
    max_text: int = 12         # instruction words, one token each (padded with PAD)
    words: tuple = ()          # word vocabulary; a typo of one reads as it, others hash to buckets
    unknown_buckets: int = 256 # token ids shared by the words not in `words` (a stable hash)
    # optional grounding part of the prompt (all off = the paper's prompt; see the last section)
    ground_colours: tuple = () # queries "where is the <colour> target?", answered from the image
    goal_query: bool = False   # "where is the named target?", answered before the actions
    goal_offset: bool = False  # with goal_query: the prompt also states (answer - agent) / 2
    agent_query: bool = False  # with goal_offset: "where is the agent?", the offset's agent
    obstacle_query: bool = False  # with goal_query: "where is the obstacle?" (and its offset)
    # transformer
    d_model: int = 64
    n_layer: int = 3
    n_head: int = 4
    mlp_ratio: int = 4
    # forward process (masking) and loss
    mask_rule: str = "block"   # 'token': t ~ U(0,1) per token (paper, literal); 'block': per block
    p_full: float = 0.25       # 'block' rule: probability that a block is fully masked
    p_full_first: float = 0.5  # 'block' rule: further probability that block 0 is fully masked
    ground_weight: float = 1.0 # weight of the grounding loss
    target_sigma: float = 2.0  # width (bins) of the Gaussian soft target; 0 = one-hot (paper)

    def __post_init__(self):
        self.words, self.ground_colours = tuple(self.words), tuple(self.ground_colours)
        self.cameras = tuple(self.cameras)
        for f in fields(self):                  # a config from a file or the command line: check types
            v, want = getattr(self, f.name), type(f.default)
            setattr(self, f.name, float(v) if want is float and type(v) is int else v)
            if type(getattr(self, f.name)) is not want:
                raise ValueError(f"invalid TBDConfig: {f.name} must be {want.__name__}, got {v!r}")
        B, problems = self.m * self.D_a, []

        def need(ok, msg):
            if not ok:
                problems.append(msg)
        need(self.H_p % self.m == 0, f"H_p={self.H_p} is not divisible by m={self.m}")
        need(1 <= self.H_a <= self.H_p, f"H_a={self.H_a} must lie in [1, H_p={self.H_p}]")
        need(1 <= self.n_d <= B, f"n_d={self.n_d} must lie in [1, B={B}]")
        need(self.decoding in ("expectation", "argmax", "mode"),
             f"decoding={self.decoding!r} is not 'expectation', 'argmax' or 'mode'")
        need(self.mode_window >= 0, f"mode_window={self.mode_window} must be >= 0")
        for name in ("temperature", "commit_noise", "target_sigma"):
            need(0 <= getattr(self, name) < math.inf, f"{name}={getattr(self, name)} must be finite and >= 0")
        need(0 <= self.first_commit <= B, f"first_commit={self.first_commit} must lie in [0, B={B}]")
        need(self.unknown_buckets >= 1, f"unknown_buckets={self.unknown_buckets} must be >= 1")
        need(self.mask_rule in ("token", "block"), f"mask_rule={self.mask_rule!r} is not 'token' or 'block'")
        need(self.d_model % 8 == 0, f"d_model={self.d_model} must be divisible by 8 (the stem's GroupNorm)")
        need(self.d_model % (2 * self.n_head) == 0,
             f"d_model={self.d_model} must be divisible by 2*n_head={2 * self.n_head}")
        need(self.image_size % 2 ** self.vision_layers == 0,
             f"image_size={self.image_size} is not divisible by 2**vision_layers")
        names_ok = all(isinstance(n, str) and n for n in self.cameras)
        need(len(set(self.cameras)) == len(self.cameras) and names_ok,
             f"cameras={self.cameras} must be distinct non-empty names")
        need(self.goal_query or not self.goal_offset, "goal_offset=True needs goal_query=True")
        need(self.goal_offset or not self.agent_query, "agent_query=True needs goal_offset=True (the offset)")
        need(self.goal_query or not self.obstacle_query, "obstacle_query=True needs goal_query=True")
        need(not self.goal_offset or self.D_s >= 2 or self.agent_query,
             f"goal_offset needs state[:, :2] to be the agent's position, but D_s={self.D_s}")
        if problems:
            raise ValueError("invalid TBDConfig: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, d):
        valid = [f.name for f in fields(cls)]
        if set(d) - set(valid):
            raise ValueError(f"unknown TBDConfig keys {sorted(set(d) - set(valid))}; valid keys: {valid}")
        return cls(**d)

    def to_dict(self):
        """Plain types only (tuples as lists), for a weights_only checkpoint."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# ----------------------------------------------------------------------------------------------------
# Tokenization (paper Sec. 4.1): MinMax to [-1, 1], N_b uniform bins shared by state and actions.

def normalize(x, lo, hi):
    """Per-dimension MinMax to [-1, 1], clipped (never wrapped) outside the training range."""
    return (2 * (x - lo) / (hi - lo).clamp_min(1e-8) - 1).clamp(-1, 1)


def denormalize(u, lo, hi):
    return (u + 1) / 2 * (hi - lo) + lo


def to_bins(u, N_b):
    """[-1, 1] -> bin index in [0, N_b); N_b uniform intervals of width 2 / N_b."""
    return ((u + 1) / 2 * N_b).floor().long().clamp(0, N_b - 1)


def bin_centres(N_b):
    """Exactly N_b centres (not linspace(-1, 1, N_b), which gives edges)."""
    return -1 + (2 * torch.arange(N_b, dtype=torch.float32) + 1) / N_b


def prompt_layout(cfg):
    """The prefix as named spans {name: slice} in token order (P = the last stop), the one place that knows
    `[visual] State: {state} , Task: {instruction} , Actions: {placeholders}` (paper Sec. 4.1). One
    placeholder per action block says how many follow (one per token would cost 25% more compute).
    The grounding spans (colour_queries, goal_queries, answer) are empty unless that part is on."""
    V = max(1, len(cfg.cameras)) * (cfg.image_size // 2 ** cfg.vision_layers) ** 2   # camera after camera
    n_q = 2 * cfg.goal_query * (1 + cfg.agent_query + cfg.obstacle_query)   # x y of each thing asked for
    n_ans = n_q + 2 * cfg.goal_offset * (1 + cfg.obstacle_query)           # the answers, then the offsets
    spans, at = {}, 0
    for name, n in (("visual", V), ("colour_queries", 2 * len(cfg.ground_colours)), ("State:", 1),
                    ("state", cfg.D_s), (", Task:", 2), ("task", cfg.max_text), ("goal_queries", n_q),
                    ("answer", n_ans), (", Actions:", 2), ("placeholders", cfg.H_p // cfg.m)):
        spans[name], at = slice(at, at + n), at + n
    return spans


def one_edit(a, b):
    """True when b is a with one letter dropped, added or changed, or two neighbouring letters swapped."""
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))   # first difference
    swapped = len(a) > i + 1 and a[i:i + 2] == b[i:i + 2][::-1] and a[i + 2:] == b[i + 2:]
    return a != b and (a[i + 1:] in (b[i:], b[i + 1:]) or a[i:] == b[i + 1:] or swapped)


class Tokenizer:
    """Vocabulary: [unknown-word buckets | prompt words + cfg.words | N_b bins | ABSENT MASK PAD PH |
    grounding queries]. Bin b is token bin0 + b (bin_token)."""
    PROMPT_WORDS = ("State:", ",", "Task:", "Actions:")

    def __init__(self, cfg):
        self.cfg, self.spans, n = cfg, prompt_layout(cfg), cfg.unknown_buckets
        self.words = list(self.PROMPT_WORDS) + [w for w in cfg.words if w not in self.PROMPT_WORDS]
        self.word_id = {w: n + i for i, w in enumerate(self.words)}
        self.bin0 = n + len(self.words)
        self.ABSENT, self.MASK, self.PAD, self.PH = (self.bin0 + cfg.N_b + i for i in range(4))
        self.where0 = self.bin0 + cfg.N_b + 4                   # x, y queries per grounding colour
        self.goal0 = self.where0 + 2 * len(cfg.ground_colours)  # x, y queries per goal query
        q = self.spans["goal_queries"]
        self.vocab_size = self.goal0 + q.stop - q.start

    def bin_token(self, bins):
        """Token ids of bin indices (a tensor or an int)."""
        return bins + self.bin0

    @staticmethod
    def words_of(text):
        """The words of a text as encode_text reads them: lower case, no punctuation, "don't" one word."""
        return re.findall(r"[^\W_]+(?:'[^\W_]+)?", text.lower())

    def encode_text(self, text):
        """One token per word, so max_text counts words. A known word is its own token; a word one edit from
        exactly one known word of >= 3 letters reads as that word (a typo); any other word is one of
        unknown_buckets tokens, by a hash that is the same in every process (crc32)."""
        ids = []
        for w in self.words_of(text):
            near = [w] if w in self.word_id else [k for k in self.cfg.words if len(k) >= 3 and one_edit(k, w)]
            bucket = zlib.crc32(w.encode()) % self.cfg.unknown_buckets
            ids.append(self.word_id[near[0]] if len(near) == 1 else bucket)
        return ids

    def prompt_ids(self, state_bins, tasks, answer_bins=None):
        """Token ids [N, P - V] of the prompt, span by span (the visual span is the image's). answer_bins
        [N, n_ans] fills the grounding answer; None leaves MASK there (not yet known)."""
        c, w, n_ans = self.cfg, self.word_id, self.spans["answer"].stop - self.spans["answer"].start
        if answer_bins is None:
            answers = [[self.MASK] * n_ans] * len(tasks)
        else:
            answers = self.bin_token(answer_bins).tolist()
        rows = []
        for sb, task, ans in zip(state_bins.tolist(), tasks, answers):
            if not isinstance(task, str) or not task.strip():
                raise ValueError(f"task must be a non-empty string, got {task!r}")
            text = self.encode_text(task)
            if not 1 <= len(text) <= c.max_text:
                raise ValueError(f"instruction {task!r} is {len(text)} words, not 1..max_text={c.max_text}")
            parts = {"colour_queries": list(range(self.where0, self.goal0)), "State:": [w["State:"]],
                     "state": [self.bin_token(b) for b in sb], ", Task:": [w[","], w["Task:"]],
                     "task": text + [self.PAD] * (c.max_text - len(text)),
                     "goal_queries": list(range(self.goal0, self.vocab_size)), "answer": ans,
                     ", Actions:": [w[","], w["Actions:"]], "placeholders": [self.PH] * (c.H_p // c.m)}
            assert all(len(parts[k]) == s.stop - s.start for k, s in self.spans.items() if k != "visual")
            rows.append([i for k in self.spans if k != "visual" for i in parts[k]])
        return torch.tensor(rows, dtype=torch.long, device=state_bins.device)


def image_keys(cfg):
    """The observation keys the model reads images from: 'observation.image', or one per named camera."""
    return [f"observation.images.{n}" for n in cfg.cameras] or ["observation.image"]


def prepare_image(image, size, key="observation.image"):
    """The one place images enter the model: this project's uint8 [N, H, W, 3] or LeRobot's float
    [N, 3, H, W] in [0, 1] -> float32 [N, 3, size, size] in [0, 1]. Another size is resized (cell means
    when shrinking, bilinear when growing; the aspect ratio is not kept)."""
    shape = list(getattr(image, "shape", []))
    if not isinstance(image, torch.Tensor) or image.ndim != 4:
        raise ValueError(f"{key} must be a tensor [N, H, W, 3] (uint8) or [N, 3, H, W] (float in [0, 1]), "
                         f"got {getattr(image, 'dtype', type(image).__name__)} {shape}")
    if image.dtype == torch.uint8:
        if image.shape[3] != 3:
            raise ValueError(f"{key}: a uint8 image must be channels-last RGB [N, H, W, 3], got {shape}")
        x = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0        # [N, H, W, 3] -> [N, 3, H, W]
    elif image.is_floating_point():
        if image.shape[1] != 3:
            raise ValueError(f"{key}: a float image must be channels-first RGB [N, 3, H, W], got {shape}")
        if not torch.isfinite(image).all():
            raise ValueError(f"{key} contains NaN or inf")
        if image.min() < 0 or image.max() > 1:
            raise ValueError(f"{key}: a float image must lie in [0, 1], got [{image.min():.3g}, "
                             f"{image.max():.3g}] (uint8 is [N, H, W, 3]; divide 0-255 floats by 255)")
        x = image.to(torch.float32)
    else:
        raise ValueError(f"{key} must be uint8 or floating point, got {image.dtype}")
    if tuple(x.shape[2:]) != (size, size):
        shrink = min(x.shape[2:]) >= size
        x = F.interpolate(x, size=(size, size), mode="area" if shrink else "bilinear",
                          align_corners=None if shrink else False)
    return x


# ----------------------------------------------------------------------------------------------------
# The doubled layout (paper Sec. 4.2, Fig. 2B): [prefix | clean stream | noisy stream].

def block_diffusion_mask(prefix_len, num_blocks, block_len):
    """Attention mask (L, L), True = may attend, for the layout [prefix | K clean slots | K noisy slots].

    - prefix -> prefix: causal, like the VLM backbone; the prefix sees no action slot
    - clean slot j -> prefix and clean slots <= j (bidirectional inside a slot)
    - noisy slot k -> prefix, clean slots <= k (anchor + x0[0..k-1]) and noisy slot k itself
    """
    P, K, B = prefix_len, num_blocks, block_len
    i = torch.arange(P + 2 * K * B)
    is_prefix, is_clean = i < P, (i >= P) & (i < P + K * B)
    is_noisy = ~is_prefix & ~is_clean
    slot = torch.where(is_prefix, -1, ((i - P) % (K * B)) // B)     # the block slot of each index
    q, k = i[:, None], i[None, :]
    causal = is_prefix[:, None] & is_prefix[None, :] & (k <= q)
    to_prefix = ~is_prefix[:, None] & is_prefix[None, :]
    to_clean = ~is_prefix[:, None] & is_clean[None, :] & (slot[None, :] <= slot[:, None])
    same_noisy = is_noisy[:, None] & is_noisy[None, :] & (slot[None, :] == slot[:, None])
    return causal | to_prefix | to_clean | same_noisy


def layout_positions(prefix_len, num_blocks, block_len):
    """RoPE positions (L,) of the doubled layout: the position half of temporal_shift."""
    P, KB = prefix_len, num_blocks * block_len
    return torch.cat([torch.arange(P), P + torch.arange(KB), P + torch.arange(KB)])


def temporal_shift(x0, block_len, anchor_id):
    """The temporal-level token shift (paper Sec. 4.2), one idea in two halves. Tokens [N, K*B] -> [N, K*B].

    Noisy block k must predict x0[k] from x0[0..k-1] only, yet sit where the next-token view of the
    backbone expects it. So the clean stream is shifted one block right: [anchor | x0 without its last
    block], with the anchor a block of MASK tokens that stands for "no action yet", and clean slot k and
    noisy slot k share the RoPE positions P + k*B + j (layout_positions). Noisy slot k thus sees, through
    block_diffusion_mask, the anchor and x0[0..k-1] at the positions of the block before it."""
    anchor = torch.full_like(x0[:, :block_len], anchor_id)
    return torch.cat([anchor, x0[:, :-block_len]], dim=1)


# ----------------------------------------------------------------------------------------------------
# Training (paper Sec. 4.2): the forward process and the masked cross-entropy.

def uniform(shape, generator, device):
    """U(0, 1) draws of `shape` from `generator` (on its own device, then moved), or torch's global RNG."""
    on = generator.device if generator is not None else device
    return torch.rand(*shape, generator=generator, device=on).to(device)


def mask_tokens(x0, block_len, mask_id, rule="block", p_full=0.25, p_full_first=0.5, generator=None):
    """Forward process (paper Eq. 1): mask token i of block k with probability t. -> (xt, masked) [N, K*B].
    'token': t_{k,i} ~ U(0,1) per token, as the paper writes it (each token masked with prob. 1/2 overall).
    'block': one t_k ~ U(0,1) per block, and whole blocks fully masked with probability p_full (block 0: a
    further p_full_first), since inference starts every block fully masked."""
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
    masked = (uniform((N, K, block_len), generator, x0.device) < t).view(N, KB)   # [N, K, B] -> [N, K*B]
    return torch.where(masked, torch.full_like(x0, mask_id), x0), masked


def soft_bin_targets(u, N_b, sigma):
    """Ordinal soft target [..., N_b] for values u [...] in [-1, 1]: the mass a Gaussian of width sigma
    (in bins) around u puts on each bin, renormalized (HL-Gauss). Bins are ordered, and one-hot
    cross-entropy treats a near miss like a far one. sigma = 0 is exactly the paper's one-hot."""
    if sigma == 0:
        return F.one_hot(to_bins(u, N_b), N_b).float()
    x = (u.float().clamp(-1, 1) + 1) / 2 * N_b                     # u in bin units: bin i covers [i, i+1)
    edges = torch.arange(N_b + 1, device=u.device, dtype=torch.float32)
    cdf = torch.special.ndtr((edges - x[..., None]) / sigma)       # [..., N_b + 1]
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)


def in_paint_prefix(masked, n_given, block_len):
    """Training-time real-time chunking: sample i's first n_given[i] tokens are given (unmasked, no loss)
    and the rest of their block fully masked, as at inference. n_given = 0 keeps a row.
    masked [N, K*B], n_given [N] -> [N, K*B]."""
    j = torch.arange(masked.shape[1], device=masked.device)[None]   # [1, K*B]
    n = n_given.to(masked.device)[:, None]                          # [N, 1]
    rest_of_block = (j // block_len == n // block_len) & (n > 0)
    return (masked | rest_of_block) & ~(j < n)


def masked_cross_entropy(logits, target, masked):
    """The paper's loss: cross-entropy averaged over the masked tokens only (0, with a gradient, if none).
    logits [N, T, C]; target [N, T] class ids or [N, T, C] probabilities (soft targets); masked [N, T]."""
    ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), reduction="none").view(masked.shape)
    return (ce * masked).sum() / masked.sum().clamp_min(1)


# ----------------------------------------------------------------------------------------------------
# Decoding (paper Sec. 4.3): confidence-ordered commits and expectation decoding.

def commit_count(remaining, steps_left, first=0, block_start=False):
    """Tokens to commit this step: ceil(remaining / steps_left), so the last step commits all. first > 0:
    a block's first step (when more follow) commits only that many, and the rest are decoded knowing them."""
    if first and block_start and steps_left > 1:
        return min(first, remaining)
    return -(-remaining // steps_left)


def gumbel(shape, generator, device):
    """Standard Gumbel noise: -log(-log U)."""
    return -torch.log(-torch.log(uniform(shape, generator, device).clamp(1e-12, 1 - 1e-12)))


def confidence_commit(probs, masked, n, temperature=0.0, noise=0.0, generator=None):
    """Commit the n most confident masked tokens (paper Sec. 4.3: confidence = the top bin's probability).
    temperature > 0: each token's candidate is a bin sampled from probs^(1 / temperature) (Gumbel-max),
    its confidence that bin's probability; noise > 0 adds Gumbel noise of that scale to the log confidence,
    so the order is sampled too (MaskGIT).
    probs [N, B, N_b], masked [N, B] -> (commit [N, B] bool, candidate bins [N, B])."""
    if temperature > 0:                        # sample: the way (mode) a token takes is drawn, not averaged
        logp = probs.clamp_min(1e-30).log()
        bins = (logp / temperature + gumbel(probs.shape, generator, probs.device)).argmax(-1)
        conf = probs.gather(-1, bins[..., None])[..., 0]
    else:
        conf, bins = probs.max(-1)
    if noise > 0:
        conf = conf.clamp_min(1e-30).log() + noise * gumbel(conf.shape, generator, probs.device)
    conf = conf.masked_fill(~masked, -float("inf"))
    top = conf.topk(n, dim=1).indices
    return torch.zeros_like(masked).scatter_(1, top, True) & masked, bins


def expectation_decode(probs, centres, window=None, around=None):
    """a = sum_x p(x) c(x) over the N_b bins (paper Sec. 4.3). probs [..., N_b] -> [...] in [-1, 1].
    With a window: only over the bins within `window` of the bin `around` [...] (default: the argmax),
    renormalized, so two modes are never averaged ('mode'); window = 0 is that bin's centre ('argmax')."""
    if window is not None:
        at = probs.argmax(-1, keepdim=True) if around is None else around[..., None]
        near = (torch.arange(probs.shape[-1], device=probs.device) - at).abs() <= window
        local = probs * near
        mass = local.sum(-1, keepdim=True)      # 0 only if the window holds no mass: then the bin's centre
        probs = torch.where(mass > 0, local / mass.clamp_min(1e-30),
                            F.one_hot(at[..., 0], probs.shape[-1]).to(probs.dtype))
    return probs @ centres


# ----------------------------------------------------------------------------------------------------
# The network: a conv stem for vision, a pre-norm transformer with RoPE and an explicit boolean mask.

def bin_embedding_init(N_b, d, std=0.02):
    """Initial embeddings [N_b, d] of the bin tokens: Fourier features of the bin centre, so neighbouring
    (ordered) bins start out similar and a hidden state that points at bin x raises its neighbours too."""
    freq = torch.logspace(0, math.log10(N_b / 4), d // 2) * math.pi / 2   # periods from 4 down to ~8 bins
    ang = bin_centres(N_b)[:, None] * freq[None]                          # [N_b, d/2]
    return torch.cat([ang.cos(), ang.sin()], 1) * std * math.sqrt(2)      # each row has norm std * sqrt(d)


def rope_angles(pos, hd):
    """cos, sin [T, 1, hd] of the rotary embedding at integer positions pos [T]; once per pass. Both
    halves of the head dim get the same angles, and sin carries the sign of the rotation, so that rope is
    two multiplies and an add over whole tensors (fewer, larger ops: the step is op-bound on a CPU)."""
    freq = 1.0 / (10000 ** (torch.arange(0, hd, 2, device=pos.device, dtype=torch.float32) / hd))
    ang = pos.to(torch.float32)[:, None] * freq[None]                   # [T, hd/2]
    cos, sin = ang.cos(), ang.sin()
    return torch.cat([cos, cos], 1)[:, None], torch.cat([-sin, sin], 1)[:, None]   # [T, hd] -> [T, 1, hd]


def rope(x, rot):
    """Rotate x [N, T, h, hd] by the angles rot = (cos, sin) of rope_angles (rotate-half form)."""
    cos, sin = (r.to(x.dtype) for r in rot)
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([x2, x1], dim=-1) * sin


class KVCache:
    """The prefix KV cache (paper Sec. 4.3): per layer the keys and values [N, h, C, hd] of the tokens
    run so far (k[i], v[i]; None while empty), and `idx`, their C layout indices."""

    def __init__(self, n_layer):
        self.k, self.v, self.idx = [None] * n_layer, [None] * n_layer, []


class Attention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.h = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)

    def forward(self, x, rot, mask, cache=None, layer=0, n_write=0, out=None):
        """x [N, T, d]; rot from rope_angles; mask [T, C + T] over (cached keys, new keys). With a cache,
        the keys and values of the first n_write new tokens are appended to it (a query writes nothing).
        out: the rows (of T) that ask, default all: every token is a key, only these are queries."""
        N, T, d = x.shape
        q, k, v = self.qkv(x).view(N, T, 3, self.h, d // self.h).unbind(2)     # 3 x [N, T, h, hd]
        rot_q = rot if out is None else (rot[0][out], rot[1][out])
        q, mask = (q, mask) if out is None else (q[:, out], mask[out])
        # rotated in the [N, T, h, hd] layout, where rot broadcasts over the heads; SDPA reads the transposes
        q, k, v = (t.transpose(1, 2) for t in (rope(q, rot_q), rope(k, rot), v))   # -> [N, h, T, hd]
        if cache is not None and cache.k[layer] is not None:           # the cached tokens' keys come first
            k, v = torch.cat([cache.k[layer], k], 2), torch.cat([cache.v[layer], v], 2)
        if cache is not None and n_write:
            C = k.shape[2] - T
            cache.k[layer], cache.v[layer] = k[:, :, :C + n_write], v[:, :, :C + n_write]
        if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):   # bf16 on a CPU: attention
            with torch.autocast("cpu", enabled=False):                    # in fp32 (bf16 backward: 3x slower)
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(N, q.shape[2], d))  # [N, h, T_q, hd] -> [N, T_q, d]


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.n1, self.n2 = nn.RMSNorm(cfg.d_model), nn.RMSNorm(cfg.d_model)
        self.attn = Attention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model), nn.GELU(),
                                 nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model))

    def forward(self, x, rot, mask, cache=None, layer=0, n_write=0, out=None):
        """x [N, T, d] -> [N, T, d], or [N, len(out), d]: only the rows `out` go on past the attention."""
        x = (x if out is None else x[:, out]) + self.attn(self.n1(x), rot, mask, cache, layer, n_write, out)
        return x + self.mlp(self.n2(x))


class VisionEncoder(nn.Module):
    """Stride-2 conv stem over RGB + two coordinate channels; each cell of the last map is a visual token.
    The input is centred per image and channel, and GroupNorm keeps small objects from drowning in the
    background."""

    def __init__(self, cfg):
        super().__init__()
        chans = [5] + [min(32 * 2 ** i, cfg.d_model) for i in range(cfg.vision_layers - 1)] + [cfg.d_model]
        layers = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GroupNorm(8, b), nn.GELU()]
        self.net = nn.Sequential(*layers[:-2])
        g = torch.linspace(-1, 1, cfg.image_size)
        self.register_buffer("coords", torch.stack(torch.meshgrid(g, g, indexing="ij")), persistent=False)

    def forward(self, x):
        """x [N, 3, S, S] in [0, 1] (prepare_image) -> visual tokens [N, (S / 2**vision_layers)**2, d]."""
        x = x.to(self.coords.dtype)
        x = (x - x.mean((2, 3), keepdim=True)) * 4
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        return self.net(x).flatten(2).transpose(1, 2)                   # [N, d, h', w'] -> [N, V, d]


class TBDVLA(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg, self.tok = cfg, Tokenizer(cfg)
        self.B, self.K = cfg.m * cfg.D_a, cfg.H_p // cfg.m
        self.spans = self.tok.spans                     # the named spans of the prefix (prompt_layout)
        self.P = self.spans["placeholders"].stop
        self.L = self.P + 2 * self.K * self.B           # the doubled layout's length
        self.vision = VisionEncoder(cfg)                # shared by the cameras, each with its own embedding
        self.embed = nn.Embedding(self.tok.vocab_size, cfg.d_model)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.norm = nn.RMSNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, self.tok.vocab_size, bias=False)
        self.apply(self._init)
        if cfg.cameras:                                 # which camera a visual token comes from
            self.camera = nn.Parameter(torch.randn(len(cfg.cameras), cfg.d_model) * 0.02)
        self.head.weight = self.embed.weight            # tied (GPT-2): reading a bin and writing it agree
        bins = self.tok.bin_token(torch.arange(cfg.N_b))
        with torch.no_grad():
            self.embed.weight[bins] = bin_embedding_init(cfg.N_b, cfg.d_model)
        # the MinMax statistics of tokenization (set_stats) travel in the checkpoint
        for name, n in (("state", cfg.D_s), ("action", cfg.D_a)):
            self.register_buffer(f"{name}_lo", torch.full((n,), -1.0))
            self.register_buffer(f"{name}_hi", torch.full((n,), 1.0))
        self.register_buffer("attn_mask", block_diffusion_mask(self.P, self.K, self.B), persistent=False)
        self.register_buffer("pos", layout_positions(self.P, self.K, self.B), persistent=False)
        self.register_buffer("centres", bin_centres(cfg.N_b), persistent=False)
        self.register_buffer("bin_tokens", bins, persistent=False)
        # the rows a loss reads (TBDVLA.loss): the grounding queries (if any), then the noisy stream
        queries = [i for name in ("colour_queries", "goal_queries") for i in range(self.L)[self.spans[name]]]
        self.n_queries = len(queries)
        rows = queries + list(range(self.L - self.K * self.B, self.L))
        self.register_buffer("loss_rows", torch.tensor(rows), persistent=False)

    @staticmethod
    def _init(mod):
        if isinstance(mod, (nn.Linear, nn.Embedding)):
            nn.init.normal_(mod.weight, std=0.02)
            if getattr(mod, "bias", None) is not None:
                nn.init.zeros_(mod.bias)

    def set_stats(self, state_lo, state_hi=None, action_lo=None, action_hi=None):
        """The MinMax ranges of tokenization: four vectors, or LeRobot's dataset_stats, a dict
        {"observation.state": {"min": [D_s], "max": [D_s]}, "action": {"min": [D_a], "max": [D_a]}}."""
        if isinstance(state_lo, dict):
            try:
                (state_lo, state_hi), (action_lo, action_hi) = ((state_lo[f]["min"], state_lo[f]["max"])
                                                                for f in ("observation.state", "action"))
            except (KeyError, TypeError):
                raise ValueError("dataset stats must hold {'observation.state': {'min', 'max'}, 'action': "
                                 f"{{'min', 'max'}}}}, got keys {sorted(state_lo)}") from None
        for name, v in zip(("state_lo", "state_hi", "action_lo", "action_hi"),
                           (state_lo, state_hi, action_lo, action_hi)):
            v, buf = torch.as_tensor(v, dtype=torch.float32), getattr(self, name)
            if v.shape != buf.shape or not torch.isfinite(v).all():
                raise ValueError(f"stats {name} must be finite, shape {list(buf.shape)}; got {v.tolist()}")
            buf.copy_(v)
        if (self.state_lo > self.state_hi).any() or (self.action_lo > self.action_hi).any():
            raise ValueError("stats: a min exceeds its max")

    def bin_logits(self, h, tokens=None):
        """Logits over the token ids `tokens` (default: the N_b bins, in order) of hidden states [..., d]."""
        logits = F.linear(h, self.head.weight[self.bin_tokens if tokens is None else tokens])
        return logits.float()                            # losses and decoding in fp32, under autocast too

    def slot(self, k, noisy=False):
        """Layout indices of block slot k of the clean stream (noisy=True: of the noisy stream)."""
        start = self.P + (self.K * noisy + k) * self.B
        return list(range(start, start + self.B))

    def read_obs(self, obs):
        """Check an observation (or batch) -> (images: one [N, 3, S, S] per camera, state [N, D_s], tasks)."""
        keys = image_keys(self.cfg)
        missing = [k for k in keys + ["observation.state", "task"] if k not in obs]
        if missing:
            raise ValueError(f"the batch lacks {missing}; this model reads {keys} (cfg.cameras="
                             f"{self.cfg.cameras}), 'observation.state' and 'task'; it holds {sorted(obs)}")
        images = [prepare_image(obs[k], self.cfg.image_size, k) for k in keys]
        state, tasks, N = obs["observation.state"], obs["task"], images[0].shape[0]
        tasks = [tasks] * N if isinstance(tasks, str) else list(tasks)
        if any(x.shape[0] != N for x in images):
            raise ValueError(f"the cameras {keys} hold different batch sizes {[x.shape[0] for x in images]}")
        finite = isinstance(state, torch.Tensor) and bool(torch.isfinite(state).all())
        if not finite or state.shape != (N, self.cfg.D_s):
            raise ValueError(f"observation.state must be a finite tensor [N={N}, D_s={self.cfg.D_s}]; got "
                             f"{list(getattr(state, 'shape', []))}" + ("" if finite else " with NaN or inf"))
        if len(tasks) != N:
            raise ValueError(f"got {len(tasks)} tasks for {N} images")
        return images, state, tasks

    def embed_prefix(self, obs, goal=None):
        """Prefix embeddings [N, P, d]: each camera's visual tokens (plus its embedding), then the prompt.
        goal [N, n_q] in [-1, 1] fills the grounding answer (teacher forcing); None leaves MASK there."""
        images, state, tasks = self.read_obs(obs)
        visual = [self.vision(x) + (self.camera[i] if self.cfg.cameras else 0) for i, x in enumerate(images)]
        state_bins = to_bins(normalize(state.float(), self.state_lo, self.state_hi), self.cfg.N_b)
        answers = None if goal is None or not self.cfg.goal_query else answer_bins(self, goal, state)
        return torch.cat(visual + [self.embed(self.tok.prompt_ids(state_bins, tasks, answers))], 1)

    def forward(self, x, idx=None, cache=None, n_write=0, out=None):
        """Hidden states [N, T, d] of the layout tokens idx (default: all L) with embeddings x [N, T, d], at
        their positions, attending to the cache and each other by block_diffusion_mask. With a cache, the
        first n_write tokens are written to it. out: the rows (of T) to return, [N, len(out), d]; the last
        layer runs only those (nothing reads its other rows: in training 60% of them)."""
        idx = list(range(x.shape[1])) if idx is None else idx
        keys = (cache.idx if cache is not None else []) + idx
        rot = rope_angles(self.pos[idx], self.cfg.d_model // self.cfg.n_head)
        mask = self.attn_mask[idx][:, keys]                              # [T, C + T]
        for i, layer in enumerate(self.blocks):
            x = layer(x, rot, mask, cache, i, n_write, out if i == len(self.blocks) - 1 else None)
        if cache is not None and n_write:
            cache.idx = cache.idx + idx[:n_write]
        return self.norm(x)

    # ---- training (paper Sec. 4.2) -------------------------------------------------------------------
    def action_tokens(self, batch):
        """Check batch['action'] [N, H_p, D_a] -> (u [N, K*B] in [-1, 1], tokens x0 [N, K*B], pad [N, K*B]
        or None). LeRobot's action_is_pad [N, H_p] marks steps past the episode's end: MASK, no loss."""
        c, action, pad = self.cfg, batch["action"], batch.get("action_is_pad")
        if action.ndim != 3 or action.shape[1:] != (c.H_p, c.D_a):
            raise ValueError(f"action must be [N, H_p={c.H_p}, D_a={c.D_a}], got {list(action.shape)}")
        if pad is not None:
            if pad.dtype != torch.bool or pad.shape != action.shape[:2]:
                raise ValueError(f"action_is_pad must be bool [N, H_p={c.H_p}], "
                                 f"got {pad.dtype} {list(pad.shape)}")
            action = action.masked_fill(pad[..., None], 0.0)              # filler: never an input or a label
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf")
        u = normalize(action, self.action_lo, self.action_hi).reshape(action.shape[0], -1)   # -> [N, K*B]
        x0 = self.tok.bin_token(to_bins(u, c.N_b))
        if pad is not None:                                         # [N, H_p] -> [N, K*B], timestep-major
            pad = pad.to(x0.device).repeat_interleave(c.D_a, 1)
            x0 = x0.masked_fill(pad, self.tok.MASK)
        return u, x0, pad

    def loss(self, batch, generator=None):
        """Masked block-diffusion training over the doubled layout, all K blocks in one pass (paper Sec. 4.2):
        the action loss, plus ground_weight x the grounding loss when that part is on."""
        c, MASK = self.cfg, self.tok.MASK
        u, x0, pad = self.action_tokens(batch)
        goal = goal_label(self, batch)
        noisy, masked = mask_tokens(x0, self.B, MASK, c.mask_rule, c.p_full, c.p_full_first, generator)
        if "action.prefix_steps" in batch:                                # training-time RTC: a given prefix
            masked = in_paint_prefix(masked, batch["action.prefix_steps"] * c.D_a, self.B)
            noisy = torch.where(masked, MASK, x0)
        if pad is not None:
            masked = masked & ~pad
        clean = temporal_shift(x0, self.B, MASK)
        h = self.forward(torch.cat([self.embed_prefix(batch, goal), self.embed(clean), self.embed(noisy)], 1),
                         out=self.loss_rows)                              # [N, len(loss_rows), d]
        out = self.action_loss(h[:, self.n_queries:], u, masked)
        ground = grounding_loss(self, h[:, :self.n_queries], batch, goal)   # None: the paper's prompt
        if ground is not None:
            out["ground_loss"], out["loss"] = ground, out["loss"] + c.ground_weight * ground
        return out

    def action_loss(self, h, u, masked):
        """The paper's loss on the noisy stream's hidden states h [N, K*B, d]: cross-entropy against soft
        targets of the actions u [N, K*B] over the masked tokens. Logs the loss of each block too."""
        target = soft_bin_targets(u, self.cfg.N_b, self.cfg.target_sigma)   # [N, K*B, N_b]
        logits = self.bin_logits(h)                                         # [N, K*B, N_b]
        loss = masked_cross_entropy(logits, target, masked)
        with torch.no_grad():
            per_block = [masked_cross_entropy(logits[:, s], target[:, s], masked[:, s])
                         for s in (slice(k * self.B, (k + 1) * self.B) for k in range(self.K))]
        return {"loss": loss, "action_loss": loss, "block_loss": torch.stack(per_block)}

    # ---- inference (paper Sec. 4.3) --------------------------------------------------------------------
    def decode_config(self, decode):
        """The config with this call's decoding options (DECODE_KEYS; None = the model's), checked."""
        over = {k: v for k, v in decode.items() if v is not None}
        if set(over) - set(DECODE_KEYS):
            raise ValueError(f"unknown decoding options {sorted(set(over) - set(DECODE_KEYS))}; "
                             f"valid: {list(DECODE_KEYS)}")
        return replace(self.cfg, **over) if over else self.cfg

    @torch.no_grad()
    def decode_chunk(self, obs, horizon=None, frozen=None, goal=None, generator=None, use_cache=True,
                     **decode):
        """Decode the first `horizon` timesteps of a chunk (paper Sec. 4.3): only the K_exec = ceil(horizon/m)
        blocks needed, left to right; each from all-MASK in n_d passes that commit the most confident tokens.
        frozen [N, F] (F a multiple of D_a): bin ids of the first F tokens, never re-predicted (hard
        in-painting for real-time chunking). decode: DECODE_KEYS overrides; a sampling decoder draws from
        `generator` (so runs repeat). use_cache=False recomputes the whole sequence every pass (a reference).
        -> dict(actions [N, K_exec*m, D_a], tokens, probs (at commit), passes, grounding_passes, goal,
        trace: one entry per pass)"""
        c, B, MASK = self.decode_config(decode), self.B, self.tok.MASK
        horizon = c.H_a if horizon is None else horizon
        if not 1 <= horizon <= c.H_p:
            raise ValueError(f"horizon={horizon} must lie in [1, H_p={c.H_p}]")
        prefix, state = self.embed_prefix(obs), obs["observation.state"]
        N, K_exec = prefix.shape[0], -(-horizon // c.m)
        bins = torch.full((N, K_exec * B), -1, dtype=torch.long, device=prefix.device)   # -1 = still masked
        probs = torch.zeros(N, K_exec * B, c.N_b, device=prefix.device)              # at commit
        if frozen is not None and frozen.shape[1]:
            nf = frozen.shape[1]
            bad_bins = frozen.min() < 0 or frozen.max() >= c.N_b
            if frozen.shape[0] != N or nf % c.D_a or nf > K_exec * B or bad_bins:
                raise ValueError(f"frozen must be [N={N}, F] bin ids with F a multiple of D_a and <= "
                                 f"{K_exec * B}")
            bins[:, :nf], probs[:, :nf] = frozen, F.one_hot(frozen, c.N_b).float()
        cache = KVCache(len(self.blocks)) if use_cache else None
        prefix, goal, grounding_passes = ground(self, prefix, state, goal, cache)
        # Tokens whose keys and values the cache still lacks: the prefix (past the grounding pass's part) and
        # the anchor, later each committed block. Each pass carries them ahead of its query, so none is spent
        # on writing alone.
        C = len(cache.idx) if use_cache else 0
        todo_idx = list(range(C, self.P)) + self.slot(0)
        todo_x = [prefix[:, C:], self.embed(torch.full((N, B), MASK, device=prefix.device))]
        trace, last_B = [], slice(-B, None)             # a pass returns only the query block
        for k in range(K_exec):
            blk = slice(k * B, (k + 1) * B)
            for s in range(c.n_d):
                masked = bins[:, blk] < 0                                   # [N, B]
                remaining = int(masked[0].sum())
                if remaining == 0:                                      # a fully frozen block costs no pass
                    break
                query = self.embed(torch.where(masked, MASK, self.tok.bin_token(bins[:, blk])))
                if use_cache:
                    idx = todo_idx + self.slot(k, noisy=True)
                    h = self.forward(torch.cat(todo_x + [query], 1), idx, cache, len(todo_idx), out=last_B)
                    todo_idx, todo_x = [], []
                else:                                           # [prefix | anchor, blocks < k | query]
                    clean = temporal_shift(self.tok.bin_token(bins[:, :(k + 1) * B]), B, MASK)
                    idx = list(range(self.P + (k + 1) * B)) + self.slot(k, noisy=True)
                    h = self.forward(torch.cat([prefix, self.embed(clean), query], 1), idx, out=last_B)
                logits = self.bin_logits(h)
                p = logits.softmax(-1)                                      # [N, B, N_b]
                n = commit_count(remaining, c.n_d - s, c.first_commit, block_start=s == 0)
                commit, best = confidence_commit(p, masked, n, c.temperature, c.commit_noise, generator)
                bins[:, blk] = torch.where(commit, best, bins[:, blk])
                probs[:, blk] = torch.where(commit[..., None], p, probs[:, blk])
                trace.append({"block": k, "step": s, "tokens": bins.clone(), "logits": logits})
            if k + 1 < K_exec:                                              # block k becomes clean slot k+1
                todo_idx = todo_idx + self.slot(k + 1)
                todo_x = todo_x + [self.embed(self.tok.bin_token(bins[:, blk]))]
        # each token -> an action: the expectation (paper), the committed bin's centre ('argmax', window 0),
        # or the expectation near the committed bin ('mode'), so a sampled token's action stays in its mode
        window = {"expectation": None, "argmax": 0, "mode": c.mode_window}[c.decoding]
        u = expectation_decode(probs, self.centres.float(), window, bins)       # [N, K_exec*B]
        u = u.view(N, -1, c.D_a)                                                # -> [N, K_exec*m, D_a]
        return {"actions": denormalize(u, self.action_lo, self.action_hi), "tokens": bins, "probs": probs,
                "passes": len(trace), "grounding_passes": grounding_passes, "goal": goal, "trace": trace}


# ----------------------------------------------------------------------------------------------------
# The optional grounding part, not in the paper: it stands in for VLM pre-training. The prompt asks
# "where is the <colour> target?" (read from the image alone), and "where is the named target / the
# agent / the obstacle?", whose answer (and the offsets target - agent, obstacle - agent) the model writes
# into the prompt before the actions, so the actions read an answer rather than re-deriving it.

def answer_bins(model, goal, state):
    """Bins [N, n_ans] of the answer to the goal queries, goal [N, n_q] (the target's x y, then the agent's,
    the obstacle's), quantized as at inference; then (goal_offset) (target - agent) / 2 and (obstacle -
    agent) / 2, the agent being its answer (agent_query) or state[:2]: arithmetic on the answer."""
    c = model.cfg
    goal = model.centres[to_bins(goal.to(state.device).float().clamp(-1, 1), c.N_b)]   # as decoded
    agent = goal[:, 2:4] if c.agent_query else state[:, :2].float()
    offsets = [goal[:, :2]] + ([goal[:, -2:]] if c.obstacle_query else [])
    parts = [goal] + ([(xy - agent) / 2 for xy in offsets] if c.goal_offset else [])
    return to_bins(torch.cat(parts, 1).clamp(-1, 1), c.N_b)


def goal_label(model, batch):
    """The goal queries' label [N, n_q]: batch['ground.goal'] (and 'ground.agent', 'ground.obstacle')."""
    c = model.cfg
    keys = [k for k, on in (("ground.goal", c.goal_query), ("ground.agent", c.agent_query),
                            ("ground.obstacle", c.obstacle_query)) if on]
    for key in keys:
        if key not in batch:
            raise ValueError(f"goal_query / agent_query / obstacle_query need the grounding label "
                             f"batch[{key!r}] (where the named target / the agent / the obstacle is); "
                             "without them train with goal_query=False")
    return torch.cat([batch[k] for k in keys], 1) if keys else None


def grounding_loss(model, h, batch, goal):
    """Cross-entropy of the queries' answers, read from their hidden states h [N, G + n_q, d] (the colour
    queries', then the goal queries'), against soft targets: the colour queries (ABSENT, one-hot, for a
    colour not in the scene), then the goal queries. None when the batch holds no grounding label the
    model asks for."""
    c, loss, G = model.cfg, None, 2 * len(model.cfg.ground_colours)
    if c.ground_colours and "ground.xy" in batch:
        tokens = F.pad(model.bin_tokens, (0, 1), value=model.tok.ABSENT)
        g = model.bin_logits(h[:, :G], tokens)                                            # [N, G, N_b + 1]
        xy = soft_bin_targets(batch["ground.xy"].flatten(1), c.N_b, c.target_sigma)     # [N, G, N_b]
        present = batch["ground.present"].bool().repeat_interleave(2, 1)[..., None]     # [N, C] -> [N, G, 1]
        absent = F.one_hot(torch.tensor(c.N_b, device=g.device), c.N_b + 1).float()
        target = torch.where(present, F.pad(xy, (0, 1)), absent)                       # [N, G, N_b + 1]
        loss = F.cross_entropy(g.flatten(0, 1), target.flatten(0, 1))
    if c.goal_query:
        g = model.bin_logits(h[:, G:])                                                   # [N, n_q, N_b]
        target = soft_bin_targets(goal.to(g.device).float(), c.N_b, c.target_sigma)
        ce = F.cross_entropy(g.flatten(0, 1), target.flatten(0, 1))
        loss = ce if loss is None else loss + ce
    return loss


def ground(model, prefix, state, goal=None, cache=None):
    """At inference (goal_query): one causal pass over the prefix up to the answer (written to the cache)
    answers the goal queries with argmax bins, or `goal` [N, n_q] does (an oracle); the answer goes into the
    prompt. -> (prefix [N, P, d], the answer in [-1, 1] or None, passes)."""
    if not model.cfg.goal_query:
        return prefix, None, 0
    A, passes = model.spans["answer"].start, 0
    if goal is None:
        h = model.forward(prefix[:, :A], list(range(A)), cache, A, out=model.spans["goal_queries"])
        goal_bins, passes = model.bin_logits(h).argmax(-1), 1                                 # [N, n_q]
    else:
        goal_bins = to_bins(goal.to(prefix.device).float().clamp(-1, 1), model.cfg.N_b)
    answers = model.embed(model.tok.bin_token(answer_bins(model, model.centres[goal_bins], state)))
    rest = prefix[:, model.spans["answer"].stop:]
    return torch.cat([prefix[:, :A], answers, rest], 1), model.centres[goal_bins], passes


# ----------------------------------------------------------------------------------------------------
# The policy at run time: LeRobot's interface, and real-time chunking around latency (paper Sec. 4.3).

class TBDPolicy(nn.Module):
    """A TBDVLA behind LeRobot's policy methods and batch keys ('observation.image' or
    'observation.images.<name>', 'observation.state', 'task', 'action', optionally 'action_is_pad'):
      forward(batch) -> (loss, dict of logged floats)       training
      select_action(obs) -> [N, D_a] (or [D_a])             one action from a queue of H_a; re-plans if empty
      predict_action_chunk(obs) -> [N, H_a, D_a]            the next H_a actions
      reset()                                               clears the queue between episodes
    The decoder's full output (tokens, probabilities, the trace of every pass) is model.decode_chunk's.

    `latency` (environment steps) is simulated as a delayed observation: a re-plan at step t sees the
    observation of step t - latency. rtc says what happens to the actions executed meanwhile:
      'none'  - ignored: the new chunk is executed from index 0
      'naive' - the new chunk is executed from index `latency`, without in-painting
      'rtc'   - frozen as the new chunk's first `latency` timesteps (hard in-painting), executed from there
    freeze: what stands for an executed action: 'executed' (the bins of the executed value, an expectation
    that can lie a bin from the argmax) or 'tokens' (the previous chunk's tokens). An episode's first chunk
    is planned synchronously. decode: DECODE_KEYS options. A sampling decoder draws from the policy's own
    generator, seeded with `seed`, so an evaluation repeats exactly."""

    def __init__(self, model, H_a=None, latency=0, rtc="rtc", freeze="executed", seed=0, **decode):
        super().__init__()
        self.model, self.H_a, self.decode = model, H_a or model.cfg.H_a, decode
        self.generator = torch.Generator(device=model.action_lo.device).manual_seed(seed)
        self.latency, self.rtc, self.freeze = latency, rtc, freeze
        self.trace = None                         # set to a list to record every denoising step
        for name, v, ok in (("rtc", rtc, ("none", "naive", "rtc")),
                            ("freeze", freeze, ("executed", "tokens"))):
            if v not in ok:
                raise ValueError(f"{name}={v!r} is not one of {ok}")
        if not 0 <= latency <= self.H_a or (rtc != "none" and self.H_a + latency > model.cfg.H_p):
            raise ValueError(f"need 0 <= latency <= H_a and H_a + latency <= H_p; got H_a={self.H_a}, "
                             f"latency={latency}, H_p={model.cfg.H_p}")
        self.reset()

    def forward(self, batch):
        """Training: the loss of a batch (TBDVLA.loss) and its parts, for the log."""
        out = self.model.loss(batch)
        return out["loss"], {k: v.detach().tolist() if torch.is_tensor(v) else v for k, v in out.items()}

    def reset(self):
        self.queue, self.history, self.prev_tokens = [], [], None
        self.passes, self.chunks, self.grounding_passes = 0, 0, 0

    @torch.no_grad()
    def predict_action_chunk(self, obs):
        """The next H_a actions [N, H_a, D_a] from a batched observation (no queue, no latency)."""
        out = self.model.decode_chunk(obs, horizon=self.H_a, generator=self.generator, **self.decode)
        return out["actions"][:, :self.H_a]

    def executed_prefix(self):
        """Bins [N, latency*D_a] of the last `latency` timesteps executed from the previous chunk ('rtc')."""
        t1, D_a = self.prev_start + self.H_a, self.model.cfg.D_a
        t0 = t1 - self.latency
        if self.freeze == "tokens":
            return self.prev_tokens[:, t0 * D_a: t1 * D_a]
        executed = normalize(self.prev_actions[:, t0: t1], self.model.action_lo, self.model.action_hi)
        return to_bins(executed, self.model.cfg.N_b).flatten(1)        # [N, latency, D_a] -> [N, latency*D_a]

    @torch.no_grad()
    def select_action(self, obs):
        """One action [N, D_a] for a batched observation, or [D_a] for a single one (state [D_s])."""
        single = obs["observation.state"].ndim == 1
        if single:                                                       # add the batch dimension
            obs = {k: ([v] if isinstance(v, str) else v) if k == "task" else
                   v[None] if k.startswith("observation.") else v for k, v in obs.items()}
        self.history = (self.history + [obs])[-(self.latency + 1):]
        if not self.queue:
            first = self.prev_tokens is None
            start = 0 if first or self.rtc == "none" else self.latency
            frozen = self.executed_prefix() if not first and self.rtc == "rtc" and self.latency else None
            out = self.model.decode_chunk(obs if first else self.history[0], horizon=start + self.H_a,
                                          frozen=frozen, generator=self.generator, **self.decode)
            self.prev_tokens, self.prev_actions, self.prev_start = out["tokens"], out["actions"], start
            self.passes, self.chunks = self.passes + out["passes"], self.chunks + 1
            self.grounding_passes += out["grounding_passes"]
            if self.trace is not None:
                self.trace.extend(out["trace"])
            self.queue = list(out["actions"][:, start: start + self.H_a].unbind(1))
        a = self.queue.pop(0)
        return a[0] if single else a
