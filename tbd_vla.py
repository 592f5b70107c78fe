"""TBD-VLA: Temporal Block Diffusion for Vision-Language-Action models, in one file.

A policy reads an image, a state and an instruction, and writes a chunk of H_p future actions as discrete
tokens in K temporal blocks of m timesteps: blocks left to right (temporal autoregression), the tokens of a
block in parallel by masked discrete diffusion in n_d confidence-ordered steps (paper Sec. 3-4). TBDConfig()
is the paper's model and prompt. An optional part (goal_query, goal_offset, agent_query, obstacle_query,
ground_colours; the toy world turns it on) stands in for VLM pre-training: the prompt asks "where is the
<colour> / named target / the agent / the obstacle?" and answers it before the actions. The paper's decoder
commits each token's most likely bin and decodes the expectation; the options temperature, commit_noise,
first_commit and decoding='mode' make it sample one way and act on that way alone (two modes never averaged).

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


DECODE_KEYS = ("n_d", "decoding", "mode_window", "temperature", "commit_noise", "first_commit")  # per call, too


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
    decoding: str = "expectation"  # 'expectation' (paper), 'argmax' (ablation) or 'mode' (mode-local expectation)
    mode_window: int = 3       # 'mode': the expectation over the bins within this many of the committed bin
    temperature: float = 0.0   # 0: commit each token's most likely bin (paper); > 0: a bin sampled at this temperature
    commit_noise: float = 0.0  # > 0: Gumbel noise of this scale on the log confidence that orders the commits (MaskGIT)
    first_commit: int = 0      # > 0: the first step of each block commits only this many tokens (the way is picked first)
    # inputs
    image_size: int = 32       # the model's square RGB input; other sizes are resized to it (prepare_image)
    cameras: tuple = ()        # camera names, read from observation.images.<name>; () = one, at observation.image
    vision_layers: int = 3     # stride-2 convs: V = (image_size / 2**vision_layers)**2 visual tokens
    max_text: int = 12         # instruction words, one token each (padded with PAD)
    words: tuple = ()          # word vocabulary; a typo of one is read as it, any other word hashes to a bucket
    unknown_buckets: int = 256 # token ids shared by the words not in `words` (by a stable hash)
    # optional grounding part of the prompt (off = the paper's prompt)
    ground_colours: tuple = () # queries "where is the <colour> target?", answered from the image alone
    goal_query: bool = False   # "where is the named target?", answered in the prompt before the actions
    goal_offset: bool = False  # with goal_query: the prompt also states (answer - state[:2]) / 2
    agent_query: bool = False  # with goal_offset: "where is the agent?" too, and the offset is taken from that answer
    obstacle_query: bool = False  # with goal_query: "where is the obstacle?" too (detour world); with goal_offset its offset
    # transformer
    d_model: int = 64
    n_layer: int = 3
    n_head: int = 4
    mlp_ratio: int = 4
    # forward process (masking) and loss
    mask_rule: str = "block"   # 'token': t_{k,i} ~ U(0,1) per token (paper, literal); 'block': one t_k per block
    p_full: float = 0.25       # 'block' rule: probability that a block is fully masked
    p_full_first: float = 0.5  # 'block' rule: further probability that block 0 is fully masked
    ground_weight: float = 1.0 # weight of the grounding loss
    target_sigma: float = 2.0  # width (in bins) of the Gaussian soft target over ordered bins; 0 = one-hot (paper)

    def __post_init__(self):
        self.words, self.ground_colours, self.cameras = tuple(self.words), tuple(self.ground_colours), tuple(self.cameras)
        for f in fields(self):                  # a config from a file or the command line: check types
            v, want = getattr(self, f.name), type(f.default)
            setattr(self, f.name, float(v) if want is float and type(v) is int else v)
            if type(getattr(self, f.name)) is not want:
                raise ValueError(f"invalid TBDConfig: {f.name} must be {want.__name__}, got {v!r}")
        B = self.m * self.D_a
        checks = [(self.H_p % self.m == 0, f"H_p={self.H_p} is not divisible by m={self.m}"),
                  (1 <= self.H_a <= self.H_p, f"H_a={self.H_a} must lie in [1, H_p={self.H_p}]"),
                  (1 <= self.n_d <= B, f"n_d={self.n_d} must lie in [1, B={B}]"),
                  (self.decoding in ("expectation", "argmax", "mode"), f"decoding={self.decoding!r} is not 'expectation', 'argmax' or 'mode'"),
                  (self.mode_window >= 0, f"mode_window={self.mode_window} must be >= 0"),
                  (0 <= self.temperature < float("inf"), f"temperature={self.temperature} must be finite and >= 0"),
                  (0 <= self.commit_noise < float("inf"), f"commit_noise={self.commit_noise} must be finite and >= 0"),
                  (0 <= self.first_commit <= B, f"first_commit={self.first_commit} must lie in [0, B={B}]"),
                  (self.unknown_buckets >= 1, f"unknown_buckets={self.unknown_buckets} must be >= 1"),
                  (self.mask_rule in ("token", "block"), f"mask_rule={self.mask_rule!r} is not 'token' or 'block'"),
                  (0 <= self.target_sigma < float("inf"), f"target_sigma={self.target_sigma} must be finite and >= 0"),
                  (self.d_model % 8 == 0, f"d_model={self.d_model} must be divisible by 8 (the vision stem's GroupNorm)"),
                  (self.d_model % (2 * self.n_head) == 0, f"d_model={self.d_model} must be divisible by 2*n_head={2 * self.n_head}"),
                  (self.image_size % 2 ** self.vision_layers == 0, f"image_size={self.image_size} is not divisible by 2**vision_layers"),
                  (len(set(self.cameras)) == len(self.cameras) and all(isinstance(n, str) and n for n in self.cameras),
                   f"cameras={self.cameras} must be distinct non-empty names"),
                  (self.goal_query or not self.goal_offset, "goal_offset=True needs goal_query=True (it is computed from its answer)"),
                  (self.goal_offset or not self.agent_query, "agent_query=True needs goal_offset=True (the offset uses its answer)"),
                  (self.goal_query or not self.obstacle_query, "obstacle_query=True needs goal_query=True (it is one more query)"),
                  (not self.goal_offset or self.D_s >= 2 or self.agent_query, f"goal_offset needs state[:, :2] to be the agent's position, but D_s={self.D_s}")]
        problems = [msg for ok, msg in checks if not ok]
        if problems:
            raise ValueError("invalid TBDConfig: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, d):
        valid = [f.name for f in fields(cls)]
        if set(d) - set(valid):
            raise ValueError(f"unknown TBDConfig keys {sorted(set(d) - set(valid))}; valid keys: {valid}")
        return cls(**d)

    def to_dict(self):
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}  # plain types only


# ----------------------------------------------------------------------------------------------------
# Tokenization (paper Sec. 4.1 "Base Model and Tokenization"): MinMax to [-1, 1], N_b uniform bins
# shared by state and actions, decoded to bin centres.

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
    """The prefix as named spans {name: slice} in token order (P = the last stop): the one place that knows the
    order of `[visual] State: {state} , Task: {instruction} , Actions: {placeholders}` (paper Sec. 4.1). The
    optional colour queries read only the image, the goal queries the instruction; the actions read their answer.
    One placeholder per action block tells how many action tokens follow (one per token: 25% more compute)."""
    V = max(1, len(cfg.cameras)) * (cfg.image_size // 2 ** cfg.vision_layers) ** 2   # each camera's tokens in turn
    n_q = 2 * cfg.goal_query * (1 + cfg.agent_query + cfg.obstacle_query)  # x y of the target (the agent, the obstacle)
    n_ans = n_q + 2 * cfg.goal_offset * (1 + cfg.obstacle_query)       # their answers, then the offsets dx dy
    spans, at = {}, 0
    for name, n in (("visual", V), ("colour_queries", 2 * len(cfg.ground_colours)), ("State:", 1), ("state", cfg.D_s),
                    (", Task:", 2), ("task", cfg.max_text), ("goal_queries", n_q), ("answer", n_ans),
                    (", Actions:", 2), ("placeholders", cfg.H_p // cfg.m)):
        spans[name], at = slice(at, at + n), at + n
    return spans


def one_edit(a, b):
    """True when b is a with one letter dropped, added or changed, or two neighbouring letters swapped."""
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))   # the first difference
    swapped = len(a) > i + 1 and a[i:i + 2] == b[i:i + 2][::-1] and a[i + 2:] == b[i + 2:]
    return a != b and (a[i + 1:] in (b[i:], b[i + 1:]) or a[i:] == b[i + 1:] or swapped)   # drop, change, add, swap


class Tokenizer:
    """Vocabulary: [unknown-word buckets | prompt words + cfg.words | N_b bins | ABSENT MASK PAD PH | grounding queries]."""
    PROMPT_WORDS = ("State:", ",", "Task:", "Actions:")

    def __init__(self, cfg):
        self.cfg, self.spans, n = cfg, prompt_layout(cfg), cfg.unknown_buckets
        self.words = list(self.PROMPT_WORDS) + [w for w in cfg.words if w not in self.PROMPT_WORDS]
        self.word_id = {w: n + i for i, w in enumerate(self.words)}
        self.bin0 = n + len(self.words)                         # first bin token
        self.ABSENT, self.MASK, self.PAD, self.PH = (self.bin0 + cfg.N_b + i for i in range(4))
        self.where0 = self.bin0 + cfg.N_b + 4                   # 2 queries (x, y) per grounding colour
        self.goal0 = self.where0 + 2 * len(cfg.ground_colours)  # 2 queries (x, y) for the named target (and the agent)
        self.vocab_size = self.goal0 + self.spans["goal_queries"].stop - self.spans["goal_queries"].start

    @staticmethod
    def words_of(text):
        """The words of a text as encode_text reads them: lower case, punctuation dropped, "don't" one word."""
        return re.findall(r"[^\W_]+(?:'[^\W_]+)?", text.lower())

    def encode_text(self, text):
        """One token per word, so max_text counts words (lower case, punctuation dropped). A known word is its
        own token; a word one edit from exactly one known word of >= 3 letters is read as that word (a typo);
        any other word is one of unknown_buckets tokens, by a hash that is the same in every process (crc32)."""
        ids = []
        for w in self.words_of(text):
            near = [w] if w in self.word_id else [k for k in self.cfg.words if len(k) >= 3 and one_edit(k, w)]
            ids.append(self.word_id[near[0]] if len(near) == 1 else zlib.crc32(w.encode()) % self.cfg.unknown_buckets)
        return ids

    def prompt_ids(self, state_bins, tasks, answer_bins=None):
        """Token ids [N, P - V] of the prompt, span by span in prompt_layout's order (the visual span is the
        image's). answer_bins [N, n_ans] fills the grounding answer; None leaves MASK there (not yet known)."""
        c, w, n_ans = self.cfg, self.word_id, self.spans["answer"].stop - self.spans["answer"].start
        answers = [[self.MASK] * n_ans] * len(tasks) if answer_bins is None else (answer_bins + self.bin0).tolist()
        rows = []
        for sb, task, ans in zip(state_bins.tolist(), tasks, answers):
            if not isinstance(task, str) or not task.strip():
                raise ValueError(f"task must be a non-empty string, got {task!r}")
            text = self.encode_text(task)
            if not 1 <= len(text) <= c.max_text:
                raise ValueError(f"instruction {task!r} is {len(text)} words, not 1..max_text={c.max_text}")
            parts = {"colour_queries": list(range(self.where0, self.goal0)), "State:": [w["State:"]],
                     "state": [self.bin0 + b for b in sb], ", Task:": [w[","], w["Task:"]],
                     "task": text + [self.PAD] * (c.max_text - len(text)), "goal_queries": list(range(self.goal0, self.vocab_size)),
                     "answer": ans, ", Actions:": [w[","], w["Actions:"]], "placeholders": [self.PH] * (c.H_p // c.m)}
            assert all(len(parts[k]) == s.stop - s.start for k, s in self.spans.items() if k != "visual")
            rows.append([i for k in self.spans if k != "visual" for i in parts[k]])
        return torch.tensor(rows, dtype=torch.long, device=state_bins.device)


def image_keys(cfg):
    """The observation keys the model reads images from: 'observation.image', or one per named camera."""
    return [f"observation.images.{n}" for n in cfg.cameras] or ["observation.image"]


def prepare_image(image, size, key="observation.image"):
    """The one place images enter the model. Takes this project's uint8 [N, H, W, 3] or LeRobot's float
    [N, 3, H, W] in [0, 1], and returns float32 [N, 3, size, size] in [0, 1]: an image of another size (or not
    square) is resized to size x size (cell means when shrinking, bilinear when growing; the aspect ratio is not kept)."""
    shape = list(getattr(image, "shape", []))
    if not isinstance(image, torch.Tensor) or image.ndim != 4:
        raise ValueError(f"{key} must be a tensor [N, H, W, 3] (uint8) or [N, 3, H, W] (float in [0, 1]), got "
                         f"{getattr(image, 'dtype', type(image).__name__)} {shape}")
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
            raise ValueError(f"{key}: a float image must lie in [0, 1], got [{image.min():.3g}, {image.max():.3g}] "
                             "(uint8 pixels are [N, H, W, 3]; divide a float 0-255 image by 255)")
        x = image.to(torch.float32)
    else:
        raise ValueError(f"{key} must be uint8 or floating point, got {image.dtype}")
    if tuple(x.shape[2:]) != (size, size):                             # shrink: the mean of each cell; grow: bilinear
        shrink = min(x.shape[2:]) >= size
        x = F.interpolate(x, size=(size, size), mode="area" if shrink else "bilinear", align_corners=None if shrink else False)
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
    L = P + 2 * K * B
    i = torch.arange(L)
    is_prefix, is_clean = i < P, (i >= P) & (i < P + K * B)
    slot = torch.where(is_prefix, -1, ((i - P) % (K * B)) // B)     # block slot of each index
    q, k = i[:, None], i[None, :]
    causal = is_prefix[:, None] & is_prefix[None, :] & (k <= q)
    to_prefix = ~is_prefix[:, None] & is_prefix[None, :]
    to_clean = ~is_prefix[:, None] & is_clean[None, :] & (slot[None, :] <= slot[:, None])
    noisy_q, noisy_k = ~is_prefix & ~is_clean, ~is_prefix & ~is_clean
    same_noisy = noisy_q[:, None] & noisy_k[None, :] & (slot[None, :] == slot[:, None])
    return causal | to_prefix | to_clean | same_noisy


def layout_positions(prefix_len, num_blocks, block_len):
    """RoPE positions (L,). Clean slot k and noisy slot k share P + k*B + j: the temporal-level token
    shift (paper Sec. 4.2), since noisy block k predicts x0[k] at the positions of the block before it."""
    P, KB = prefix_len, num_blocks * block_len
    return torch.cat([torch.arange(P), P + torch.arange(KB), P + torch.arange(KB)])


def shift_blocks(x0, block_len, anchor_id):
    """Temporal-level token shift: clean stream = [anchor s | x0 without its last block]. [N, K*B]."""
    anchor = torch.full_like(x0[:, :block_len], anchor_id)
    return torch.cat([anchor, x0[:, :-block_len]], dim=1)


def uniform(shape, generator, device):
    """U(0, 1) draws of `shape` from `generator` (on its own device, then moved), or from torch's global RNG."""
    return torch.rand(*shape, generator=generator, device=generator.device if generator else device).to(device)


def mask_tokens(x0, block_len, mask_id, rule="block", p_full=0.25, p_full_first=0.5, generator=None):
    """Forward process (paper Eq. 1): mask token i of block k with probability t. Returns xt and the mask, [N, K*B].
    'token': t_{k,i} ~ U(0,1) per token, as the paper writes it (each token masked with prob. 1/2 overall).
    'block': one t_k ~ U(0,1) per block, and whole blocks fully masked with probability p_full (block 0: a
    further p_full_first), since inference starts every block fully masked."""
    N, KB = x0.shape
    K = KB // block_len
    rand = lambda *s: uniform(s, generator, x0.device)
    if rule == "token":
        t = rand(N, K, block_len)
    elif rule == "block":
        full = rand(N, K, 1) < p_full
        full[:, 0] |= rand(N, 1) < p_full_first
        t = torch.where(full, torch.ones(()), rand(N, K, 1))
    else:
        raise ValueError(f"unknown mask rule {rule!r}")
    masked = (rand(N, K, block_len) < t).view(N, KB)                # [N, K, B] -> [N, K*B]
    return torch.where(masked, torch.full_like(x0, mask_id), x0), masked


def soft_bin_targets(u, N_b, sigma):
    """Ordinal soft target [..., N_b] for values u [...] in [-1, 1]: the mass that a Gaussian of width sigma
    (in bins) around u puts on each bin, renormalized (the histogram loss, HL-Gauss). Bins are ordered: one-hot
    cross-entropy treats a near miss like a far one. sigma = 0 is exactly the paper's one-hot of to_bins(u)."""
    if sigma == 0:
        return F.one_hot(to_bins(u, N_b), N_b).float()
    x = (u.float().clamp(-1, 1) + 1) / 2 * N_b                     # u in bin units: bin i covers [i, i+1)
    edges = torch.arange(N_b + 1, device=u.device, dtype=torch.float32)
    cdf = torch.special.ndtr((edges - x[..., None]) / sigma)       # [..., N_b + 1]
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)


def in_paint_prefix(masked, n_given, block_len):
    """Training-time real-time chunking: sample i's first n_given[i] tokens are given (unmasked, no loss) and the
    rest of their block is fully masked, as at inference. n_given = 0 keeps a row. [N, K*B], [N] -> [N, K*B]."""
    j = torch.arange(masked.shape[1], device=masked.device)[None]   # [1, K*B]
    n = n_given.to(masked.device)[:, None]                          # [N, 1]
    given = j < n
    rest_of_block = (j // block_len == n // block_len) & (n > 0)
    return (masked | rest_of_block) & ~given


def masked_cross_entropy(logits, target, masked):
    """Paper's loss: cross-entropy averaged over masked tokens only; 0 (with a gradient) if none is masked.
    logits [N, T, C]; target [N, T] class ids, or [N, T, C] probabilities (soft targets); masked [N, T]."""
    ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), reduction="none").view(masked.shape)
    return (ce * masked).sum() / masked.sum().clamp_min(1)


# ----------------------------------------------------------------------------------------------------
# Decoding (paper Sec. 4.3): confidence-ordered commits and expectation decoding.

def commit_count(remaining, steps_left, first=0, block_start=False):
    """Tokens to commit this step: ceil(remaining / steps_left); the last step commits all. first > 0: the first
    step of a block (when more steps follow) commits only that many, so the rest are decoded knowing them."""
    if first and block_start and steps_left > 1:
        return min(first, remaining)
    return -(-remaining // steps_left)


def gumbel(shape, generator, device):
    """Standard Gumbel noise: -log(-log U)."""
    return -torch.log(-torch.log(uniform(shape, generator, device).clamp(1e-12, 1 - 1e-12)))


def confidence_commit(probs, masked, n, temperature=0.0, noise=0.0, generator=None):
    """Commit n masked tokens, the most confident first (paper Sec. 4.3: confidence = top bin probability).
    temperature > 0: each token's candidate is a bin sampled from probs^(1 / temperature) (Gumbel-max), and its
    confidence is that bin's probability; noise > 0 adds Gumbel noise of that scale to the log confidence, so the
    order is sampled too (MaskGIT). probs [N, B, N_b], masked [N, B] -> (commit [N, B] bool, candidates [N, B])."""
    if temperature > 0:                        # sample: the way (mode) a token takes is drawn, not averaged
        logp = probs.clamp_min(1e-30).log()
        tokens = (logp / temperature + gumbel(probs.shape, generator, probs.device)).argmax(-1)
        conf = probs.gather(-1, tokens[..., None])[..., 0]
    else:
        conf, tokens = probs.max(-1)
    if noise > 0:
        conf = conf.clamp_min(1e-30).log() + noise * gumbel(conf.shape, generator, probs.device)
    conf = conf.masked_fill(~masked, -float("inf"))
    top = conf.topk(n, dim=1).indices
    commit = torch.zeros_like(masked).scatter_(1, top, True) & masked
    return commit, tokens


def expectation_decode(probs, centres, window=None, around=None):
    """a = sum_x p(x) c(x) over the N_b bins (paper Sec. 4.3). probs [..., N_b] -> [...] in [-1, 1]. With a window,
    only over the bins within `window` of the bin `around` [...] (default: the argmax), renormalized (mode-local:
    two modes are never averaged); window = 0 is that bin's centre (argmax decoding)."""
    if window is not None:
        at = probs.argmax(-1, keepdim=True) if around is None else around[..., None]
        near = (torch.arange(probs.shape[-1], device=probs.device) - at).abs() <= window
        local = probs * near
        mass = local.sum(-1, keepdim=True)                           # 0 only if the window holds no mass at all:
        probs = torch.where(mass > 0, local / mass.clamp_min(1e-30),  # then the centre of the bin itself
                            F.one_hot(at[..., 0], probs.shape[-1]).to(probs.dtype))
    return probs @ centres


def bin_embedding_init(N_b, d, std=0.02):
    """Initial embeddings [N_b, d] of the bin tokens: Fourier features of the bin centre, so that neighbouring
    (ordered) bins start out similar and a hidden state that points at bin x raises its neighbours' logits too."""
    freq = torch.logspace(0, math.log10(N_b / 4), d // 2) * math.pi / 2          # from a period of 4 down to ~8 bins
    ang = bin_centres(N_b)[:, None] * freq[None]                               # [N_b, d/2]
    return torch.cat([ang.cos(), ang.sin()], 1) * std * math.sqrt(2)           # each row has norm std * sqrt(d)


# ----------------------------------------------------------------------------------------------------
# The network: a conv stem for vision, a pre-norm transformer with RoPE and an explicit boolean mask.

def rope_angles(pos, hd):
    """cos, sin [T, hd/2] of the rotary embedding at integer positions pos [T]; computed once per pass."""
    freq = 1.0 / (10000 ** (torch.arange(0, hd, 2, device=pos.device, dtype=torch.float32) / hd))
    ang = pos.to(torch.float32)[:, None] * freq[None]                 # [T, hd/2]
    return ang.cos(), ang.sin()


def rope(x, rot):
    """Rotate x [N, h, T, hd] by the angles rot = (cos, sin) (rotate-half form)."""
    cos, sin = (r.to(x.dtype) for r in rot)
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


class Attention(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.h = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=False)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model, bias=False)

    def forward(self, x, rot, mask, cache=None, n_write=0):
        """x [N, T, d]; rot from rope_angles; mask [T, C + T] over (cached keys, new keys). The first n_write new tokens'
        keys and values are appended to `cache` (a dict), so query-only passes never write it."""
        N, T, d = x.shape
        q, k, v = self.qkv(x).view(N, T, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)  # 3 x [N, h, T, hd]
        q, k = rope(q.contiguous(), rot), rope(k.contiguous(), rot)       # on the strided views of qkv the muls cost more
        past = cache is not None and "k" in cache                     # keys of the cached tokens come first
        k_all, v_all = (torch.cat([cache["k"], k], 2), torch.cat([cache["v"], v], 2)) if past else (k, v)
        if cache is not None and n_write:
            cache["k"], cache["v"] = k_all[:, :, : k_all.shape[2] - T + n_write], v_all[:, :, : v_all.shape[2] - T + n_write]
        y = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(N, T, d))          # [N, h, T, hd] -> [N, T, d]


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.n1, self.n2 = nn.RMSNorm(cfg.d_model), nn.RMSNorm(cfg.d_model)
        self.attn = Attention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model), nn.GELU(),
                                 nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model))

    def forward(self, x, rot, mask, cache=None, n_write=0):
        x = x + self.attn(self.n1(x), rot, mask, cache, n_write)
        return x + self.mlp(self.n2(x))


class VisionEncoder(nn.Module):
    """Stride-2 conv stem over RGB + two coordinate channels; each cell of the last map is a visual token. The
    input is centred per image and channel, and GroupNorm keeps small objects from drowning in the background."""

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
        """x [N, 3, S, S] in [0, 1] (from prepare_image) -> visual tokens [N, (S / 2**vision_layers)**2, d]."""
        x = x.to(self.coords.dtype)
        x = (x - x.mean((2, 3), keepdim=True)) * 4
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        return self.net(x).flatten(2).transpose(1, 2)                 # [N, d, h', w'] -> [N, V, d]


class KVCache:
    """The prefix KV cache (paper Sec. 4.3): per layer the keys and values [N, h, C, hd] of the tokens already run,
    and their layout indices `idx`. `append`ed tokens wait; the next pass computes and writes them."""

    def __init__(self, n_layer):
        self.layers, self.idx = [dict() for _ in range(n_layer)], []
        self.wait_idx, self.wait_x = [], []               # layout indices and embeddings [N, ., d] still to write

    def append(self, idx, x):
        self.wait_idx, self.wait_x = self.wait_idx + list(idx), self.wait_x + [x]

    def extend(self, idx):
        """A pass has written the keys and values of the tokens idx."""
        self.idx = self.idx + list(idx)
        assert all(layer["k"].shape[2] == len(self.idx) for layer in self.layers), "KV cache and its indices disagree"


class TBDVLA(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg, self.tok = cfg, Tokenizer(cfg)
        self.B, self.K = cfg.m * cfg.D_a, cfg.H_p // cfg.m
        self.span = self.tok.spans                        # named spans of the prefix (prompt_layout)
        self.P = self.span["placeholders"].stop
        self.vision = VisionEncoder(cfg)                # shared by the cameras; each adds its own learned embedding
        self.embed = nn.Embedding(self.tok.vocab_size, cfg.d_model)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.norm = nn.RMSNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, self.tok.vocab_size, bias=False)
        self.apply(self._init)
        if cfg.cameras:                                 # which camera a visual token comes from
            self.camera = nn.Parameter(torch.randn(len(cfg.cameras), cfg.d_model) * 0.02)
        self.head.weight = self.embed.weight          # tied, as in GPT-2: reading a bin and writing it agree
        with torch.no_grad():
            self.embed.weight[self.tok.bin0: self.tok.bin0 + cfg.N_b] = bin_embedding_init(cfg.N_b, cfg.d_model)
        # normalization statistics from the training data (set_stats); they travel in the checkpoint
        for name, n in (("state_lo", cfg.D_s), ("state_hi", cfg.D_s), ("action_lo", cfg.D_a), ("action_hi", cfg.D_a)):
            self.register_buffer(name, torch.full((n,), -1.0 if name.endswith("lo") else 1.0))
        self.register_buffer("mask", block_diffusion_mask(self.P, self.K, self.B), persistent=False)
        self.register_buffer("pos", layout_positions(self.P, self.K, self.B), persistent=False)
        self.register_buffer("centres", bin_centres(cfg.N_b), persistent=False)
        self.register_buffer("bin_ids", torch.arange(cfg.N_b) + self.tok.bin0, persistent=False)   # the N_b bin tokens

    @staticmethod
    def _init(mod):
        if isinstance(mod, (nn.Linear, nn.Embedding)):
            nn.init.normal_(mod.weight, std=0.02)
            if getattr(mod, "bias", None) is not None:
                nn.init.zeros_(mod.bias)

    def set_stats(self, state_lo, state_hi=None, action_lo=None, action_hi=None):
        """The MinMax ranges of tokenization: four vectors, or LeRobot's dataset_stats, a dict {"observation.state":
        {"min": [D_s], "max": [D_s], ...}, "action": {"min": [D_a], "max": [D_a], ...}} (other keys are ignored)."""
        if isinstance(state_lo, dict):
            try:
                (state_lo, state_hi), (action_lo, action_hi) = ((state_lo[f]["min"], state_lo[f]["max"])
                                                                for f in ("observation.state", "action"))
            except (KeyError, TypeError):
                raise ValueError("dataset stats must hold {'observation.state': {'min', 'max'}, 'action': {'min', 'max'}}, "
                                 f"got keys {sorted(state_lo)}") from None
        for name, v in zip(("state_lo", "state_hi", "action_lo", "action_hi"), (state_lo, state_hi, action_lo, action_hi)):
            v, buf = torch.as_tensor(v, dtype=torch.float32), getattr(self, name)
            if v.shape != buf.shape or not torch.isfinite(v).all():
                raise ValueError(f"stats {name} must be finite, shape {list(buf.shape)}; got {v.tolist()}")
            buf.copy_(v)
        if (self.state_lo > self.state_hi).any() or (self.action_lo > self.action_hi).any():
            raise ValueError("stats: a min exceeds its max")

    def bin_logits(self, h, ids=None):
        """Logits over the tokens `ids` (default: the N_b bins, in order) from hidden states [..., d]."""
        return F.linear(h, self.head.weight[self.bin_ids if ids is None else ids])

    def clean_idx(self, k, noisy=False):
        """Layout indices of block slot k in the clean stream (noisy=True: in the noisy stream)."""
        return list(range(self.P + (self.K * noisy + k) * self.B, self.P + (self.K * noisy + k + 1) * self.B))

    def read_obs(self, obs):
        """Check an observation (or batch) and return (images: one [N, 3, S, S] per camera, state [N, D_s], tasks)."""
        keys = image_keys(self.cfg)
        missing = [k for k in keys + ["observation.state", "task"] if k not in obs]
        if missing:
            raise ValueError(f"the batch lacks {missing}; this model reads {keys} (cfg.cameras={self.cfg.cameras}), "
                             f"'observation.state' and 'task'; it holds {sorted(obs)}")
        images = [prepare_image(obs[k], self.cfg.image_size, k) for k in keys]
        state, tasks, N = obs["observation.state"], obs["task"], images[0].shape[0]
        tasks = [tasks] * N if isinstance(tasks, str) else list(tasks)
        if any(x.shape[0] != N for x in images):
            raise ValueError(f"the cameras {keys} hold different batch sizes {[x.shape[0] for x in images]}")
        finite = isinstance(state, torch.Tensor) and bool(torch.isfinite(state).all())
        if not finite or state.shape != (N, self.cfg.D_s):
            raise ValueError(f"observation.state must be a finite tensor [N={N}, D_s={self.cfg.D_s}]; got "
                             f"{list(getattr(state, 'shape', []))}" + ("" if finite else " with NaN or inf, or not a tensor"))
        if len(tasks) != N:
            raise ValueError(f"got {len(tasks)} tasks for {N} images")
        return images, state, tasks

    def answer_bins(self, goal, state):
        """Bins [N, n_ans] of the grounding answer goal [N, n_q] (the target's x y, then the agent's with agent_query,
        then the obstacle's with obstacle_query), quantized as at inference, then (goal_offset) the offsets
        (target - agent) / 2 and (obstacle - agent) / 2, the agent being its answer (agent_query) or state[:2]:
        arithmetic on the answer, like a calculator's result."""
        c = self.cfg
        goal = self.centres[to_bins(goal.to(state.device).float().clamp(-1, 1), c.N_b)]  # as decoded at inference
        agent = goal[:, 2:4] if c.agent_query else state[:, :2].float()
        offsets = [goal[:, :2]] + ([goal[:, -2:]] if c.obstacle_query else [])
        parts = [goal] + ([(xy - agent) / 2 for xy in offsets] if c.goal_offset else [])
        return to_bins(torch.cat(parts, 1).clamp(-1, 1), c.N_b)

    def goal_label(self, batch):
        """The goal queries' label [N, n_q] from batch['ground.goal'] (and 'ground.agent', 'ground.obstacle')."""
        c = self.cfg
        keys = [k for k, on in (("ground.goal", c.goal_query), ("ground.agent", c.agent_query),
                                ("ground.obstacle", c.obstacle_query)) if on]
        for key in keys:
            if key not in batch:
                raise ValueError(f"goal_query / agent_query / obstacle_query need the grounding label batch[{key!r}] (where "
                                 "the named target / the agent / the obstacle is); without them train with goal_query=False")
        return torch.cat([batch[k] for k in keys], 1) if keys else None

    def embed_prefix(self, obs, goal=None):
        """Prefix embeddings [N, P, d]: each camera's visual tokens (plus its embedding), then the embedded prompt.
        goal [N, n_q] in [-1, 1] fills the grounding answer (teacher forcing); None leaves MASK there (decode_chunk)."""
        images, state, tasks = self.read_obs(obs)
        visual = [self.vision(x) + (self.camera[i] if self.cfg.cameras else 0) for i, x in enumerate(images)]
        state_bins = to_bins(normalize(state.float(), self.state_lo, self.state_hi), self.cfg.N_b)
        answers = None if goal is None or not self.cfg.goal_query else self.answer_bins(goal, state)
        ids = self.tok.prompt_ids(state_bins, tasks, answers)
        return torch.cat(visual + [self.embed(ids)], 1)

    def forward(self, x, idx=None, cache=None, n_write=0):
        """Hidden states [N, T, d] of the layout tokens idx (default: all L) with embeddings x [N, T, d], at their
        positions, attending to the cache and each other by block_diffusion_mask; the first n_write are cached."""
        idx = list(range(x.shape[1])) if idx is None else idx
        keys = (cache.idx if cache is not None else []) + idx
        rot = rope_angles(self.pos[idx], self.cfg.d_model // self.cfg.n_head)
        mask = self.mask[idx][:, keys]                                   # [T, C + T]
        for i, blk in enumerate(self.blocks):
            x = blk(x, rot, mask, None if cache is None else cache.layers[i], n_write)
        if cache is not None and n_write:
            cache.extend(idx[:n_write])
        return self.norm(x)

    # ---- training (paper Sec. 4.2) -------------------------------------------------------------------
    def loss(self, batch, generator=None):
        """Masked block-diffusion loss over the doubled layout: all K blocks in one pass (paper Sec. 4.2)."""
        c, tok, S, KB = self.cfg, self.tok, self.span, self.K * self.B
        action, pad = batch["action"], batch.get("action_is_pad")
        if action.ndim != 3 or action.shape[1:] != (c.H_p, c.D_a):
            raise ValueError(f"action must be [N, H_p={c.H_p}, D_a={c.D_a}], got {list(action.shape)}")
        if pad is not None:                                               # LeRobot: steps past the episode's end
            if pad.dtype != torch.bool or pad.shape != action.shape[:2]:
                raise ValueError(f"action_is_pad must be bool [N, H_p={c.H_p}], got {pad.dtype} {list(pad.shape)}")
            action = action.masked_fill(pad[..., None], 0.0)              # filler: never an input, never a label
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf")
        goal = self.goal_label(batch)
        prefix = self.embed_prefix(batch, goal)
        u = normalize(action, self.action_lo, self.action_hi).reshape(-1, KB)   # [N, H_p, D_a] -> [N, K*B]
        x0 = to_bins(u, c.N_b) + tok.bin0
        if pad is not None:                                               # [N, H_p] -> [N, K*B], timestep-major
            pad = pad.to(x0.device).repeat_interleave(c.D_a, 1)
            x0 = x0.masked_fill(pad, tok.MASK)                            # padded steps read as unknown in both streams
        clean = shift_blocks(x0, self.B, tok.MASK)
        noisy, masked = mask_tokens(x0, self.B, tok.MASK, c.mask_rule, c.p_full, c.p_full_first, generator)
        if "action.prefix_steps" in batch:                                # training-time RTC: a given prefix
            masked = in_paint_prefix(masked, batch["action.prefix_steps"] * c.D_a, self.B)
            noisy = torch.where(masked, tok.MASK, x0)                     # the same rule, on the new mask
        if pad is not None:
            masked = masked & ~pad                                        # and carry no loss
        x = torch.cat([prefix, self.embed(clean), self.embed(noisy)], 1)  # [N, L, d]
        h = self.forward(x)
        target = soft_bin_targets(u, c.N_b, c.target_sigma)                # [N, K*B, N_b]
        logits = self.bin_logits(h[:, self.P + KB:])                      # [N, K*B, N_b]
        action_loss = masked_cross_entropy(logits, target, masked)
        split = lambda t: t.detach().unflatten(1, (self.K, self.B)).unbind(1)   # [N, K*B, ...] -> K x [N, B, ...]
        per_block = [masked_cross_entropy(*a) for a in zip(*map(split, (logits, target, masked)))]   # for the log
        out = {"action_loss": action_loss, "block_loss": torch.stack(per_block)}
        if c.ground_colours and "ground.xy" in batch:                    # "where is the <colour> target?"
            g = self.bin_logits(h[:, S["colour_queries"]], F.pad(self.bin_ids, (0, 1), value=tok.ABSENT))   # [N, G, N_b + 1]
            xy = soft_bin_targets(batch["ground.xy"].flatten(1), c.N_b, c.target_sigma)  # [N, C, 2] -> [N, G, N_b]
            present = batch["ground.present"].bool().repeat_interleave(2, 1)[..., None]  # [N, C] -> [N, G, 1]
            absent = F.one_hot(torch.tensor(c.N_b, device=g.device), c.N_b + 1).float()  # ABSENT stays one-hot
            target = torch.where(present, F.pad(xy, (0, 1)), absent)                    # [N, G, N_b + 1]
            out["ground_loss"] = F.cross_entropy(g.flatten(0, 1), target.flatten(0, 1))
        if c.goal_query:                                                  # "where is the named target?"
            g = self.bin_logits(h[:, S["goal_queries"]])                   # [N, n_q, N_b]
            target = soft_bin_targets(goal.to(g.device).float(), c.N_b, c.target_sigma)   # [N, n_q, N_b]
            out["ground_loss"] = out.get("ground_loss", 0.0) + F.cross_entropy(g.flatten(0, 1), target.flatten(0, 1))
        out["loss"] = action_loss + c.ground_weight * out.get("ground_loss", 0.0)
        return out

    # ---- inference (paper Sec. 4.3), in the steps ground, prefill, denoise a block, append it ----------
    def start_chunk(self, obs, horizon, frozen, decode):
        """Check the arguments, embed the prefix, and set up the chunk: bins [N, K_exec*B] (-1 = still masked)
        and the committed tokens' probabilities [N, K_exec*B, N_b]; frozen bins [N, F] are committed already.
        decode: overrides of the config's decoding fields (DECODE_KEYS); returns the config they make."""
        B, over = self.B, {k: v for k, v in decode.items() if v is not None}
        if set(over) - set(DECODE_KEYS):
            raise ValueError(f"unknown decoding options {sorted(set(over) - set(DECODE_KEYS))}; valid: {list(DECODE_KEYS)}")
        c = replace(self.cfg, **over) if over else self.cfg                # checked as in the config
        horizon = c.H_a if horizon is None else horizon
        if not 1 <= horizon <= c.H_p:
            raise ValueError(f"horizon={horizon} must lie in [1, H_p={c.H_p}]")
        prefix, state = self.embed_prefix(obs), obs["observation.state"]
        N, K_exec, dev = prefix.shape[0], -(-horizon // c.m), prefix.device   # decode only the blocks needed
        bins = torch.full((N, K_exec * B), -1, dtype=torch.long, device=dev)
        probs = torch.zeros(N, K_exec * B, c.N_b, device=dev)
        if frozen is not None and frozen.shape[1]:                         # an empty prefix freezes nothing
            nf = frozen.shape[1]
            if frozen.shape[0] != N or nf % c.D_a or nf > K_exec * B or frozen.min() < 0 or frozen.max() >= c.N_b:
                raise ValueError(f"frozen must be [N={N}, F] bin ids with F a multiple of D_a and <= {K_exec * B}")
            bins[:, :nf] = frozen
            probs[:, :nf] = F.one_hot(frozen, c.N_b).float()
        return prefix, state, bins, probs, c

    def ground(self, prefix, state, goal=None, cache=None):
        """Optional (goal_query): one causal pass (written to the cache) answers "where is the named target?" (and the
        agent, the obstacle) with argmax bins, or `goal` [N, n_q] does (oracle), and the answer goes into the prompt."""
        if not self.cfg.goal_query:
            return prefix, None, 0
        A, passes = self.span["answer"].start, 0
        if goal is None:
            h = self.forward(prefix[:, :A], list(range(A)), cache, A)
            goal_bins, passes = self.bin_logits(h[:, self.span["goal_queries"]]).argmax(-1), 1   # [N, n_q]
        else:
            goal_bins = to_bins(goal.to(prefix.device).float().clamp(-1, 1), self.cfg.N_b)
        answers = self.embed(self.answer_bins(self.centres[goal_bins], state) + self.tok.bin0)   # [N, n_ans, d]
        return torch.cat([prefix[:, :A], answers, prefix[:, self.span["answer"].stop:]], 1), self.centres[goal_bins], passes

    def denoise_block(self, k, bins, probs, c, hidden, log, generator=None):
        """Denoise block k from [MASK] (but frozen tokens) in c.n_d passes (paper Sec. 4.3); each commits the most
        confident masked tokens, the last all (c's temperature, commit_noise and first_commit may sample them).
        hidden(query [N, B, d]) runs a pass: block k's hidden states."""
        blk, tok, n_d = slice(k * self.B, (k + 1) * self.B), self.tok, c.n_d
        for s in range(n_d):
            masked = bins[:, blk] < 0                                       # [N, B]
            remaining = int(masked[0].sum())
            if remaining == 0:                                              # a fully frozen block costs no pass
                break
            lg = self.bin_logits(hidden(self.embed(torch.where(masked, tok.MASK, bins[:, blk] + tok.bin0)))).float()
            p = lg.softmax(-1)                                              # [N, B, N_b]
            n = commit_count(remaining, n_d - s, c.first_commit, block_start=s == 0)
            commit, best = confidence_commit(p, masked, n, c.temperature, c.commit_noise, generator)
            bins[:, blk] = torch.where(commit, best, bins[:, blk])
            probs[:, blk] = torch.where(commit[..., None], p, probs[:, blk])
            log.append({"block": k, "step": s, "tokens": bins.clone(), "logits": lg})

    def finish_chunk(self, bins, probs, c, log, goal, grounding_passes):
        """Decode every committed token to a continuous action: expectation over its distribution (paper), or
        the committed bin's centre ('argmax', window 0), or the expectation near the committed bin ('mode'), so
        that a sampled token's action stays in the mode it was sampled from."""
        window = {"expectation": None, "argmax": 0, "mode": c.mode_window}[c.decoding]
        u = expectation_decode(probs, self.centres.float(), window, bins)
        u = u.view(bins.shape[0], -1, c.D_a)                              # [N, K_exec*B] -> [N, K_exec*m, D_a]
        return {"actions": denormalize(u, self.action_lo, self.action_hi), "tokens": bins, "passes": len(log),
                "grounding_passes": grounding_passes, "goal": goal, "trace": log, "probs": probs}

    @torch.no_grad()
    def decode_chunk(self, obs, horizon=None, frozen=None, goal=None, generator=None, **decode):
        """Decode the first `horizon` timesteps of a chunk (paper Sec. 4.3): only the K_exec = ceil(horizon / m)
        blocks needed, left to right, on the prefix KV cache (prefix, anchor, committed blocks). What waits to be
        written rides along with the next denoising pass, so every pass denoises. `frozen` [N, F] (F a multiple
        of D_a): bin ids of the first F tokens, never re-predicted (hard in-painting for real-time chunking).
        decode: overrides of the config's decoding fields (n_d, decoding, temperature, ...; DECODE_KEYS); a
        sampling decoder draws from `generator` (a torch.Generator, so that runs repeat) or torch's global RNG.
        -> dict(actions [N, K_exec*m, D_a], tokens, probs (at commit), passes, grounding_passes, goal, trace)"""
        prefix, state, bins, probs, c = self.start_chunk(obs, horizon, frozen, decode)
        cache, log, N = KVCache(len(self.blocks)), [], prefix.shape[0]
        prefix, goal, grounding_passes = self.ground(prefix, state, goal, cache)
        cache.append(range(len(cache.idx), self.P), prefix[:, len(cache.idx):])         # prefill: the prefix
        cache.append(self.clean_idx(0), self.embed(torch.full((N, self.B), self.tok.MASK, device=prefix.device)))  # anchor

        def hidden(k, query):                                   # one pass: write what waits, query noisy slot k
            idx, x, cache.wait_idx, cache.wait_x = cache.wait_idx, cache.wait_x, [], []
            return self.forward(torch.cat(x + [query], 1), idx + self.clean_idx(k, noisy=True), cache, len(idx))[:, len(idx):]

        K_exec = bins.shape[1] // self.B
        for k in range(K_exec):
            self.denoise_block(k, bins, probs, c, lambda q: hidden(k, q), log, generator)
            if k + 1 < K_exec:                                  # append the committed block as clean slot k+1
                cache.append(self.clean_idx(k + 1), self.embed(bins[:, k * self.B:(k + 1) * self.B] + self.tok.bin0))
        return self.finish_chunk(bins, probs, c, log, goal, grounding_passes)


# ----------------------------------------------------------------------------------------------------
# The policy at run time: LeRobot's interface (forward, select_action with an action queue, reset,
# predict_action_chunk), and real-time chunking around inference latency (paper Sec. 4.4).

class TBDPolicy(nn.Module):
    """A TBDVLA behind LeRobot's policy methods and batch keys ('observation.image' or
    'observation.images.<name>', 'observation.state', 'task', 'action', optionally 'action_is_pad'):
      forward(batch) -> (loss, dict of logged floats)       training
      select_action(obs) -> [N, D_a] (or [D_a])             one action, from a queue of H_a; re-plans when empty
      predict_action_chunk(obs) -> [N, H_a, D_a]            the next H_a actions, a tensor
      reset()                                               clears the queue between episodes
    The full decoder output (tokens, their probabilities, the trace of every pass) is model.decode_chunk's.

    `latency` (in environment steps) is simulated as a delayed observation: a re-plan at step t sees the
    observation of step t - latency. rtc picks what happens to the actions executed meanwhile:
      'none'  - ignore them and execute the new chunk from index 0
      'naive' - execute the new chunk from index `latency`, without in-painting
      'rtc'   - freeze them as the chunk's first `latency` timesteps (hard in-painting), execute from there
    freeze: what stands for an executed action, 'executed' (the bins of the executed value, an expectation
    that can lie a bin away from the argmax) or 'tokens' (the previous chunk's committed tokens). The first
    chunk of an episode is planned synchronously: nothing has been executed yet. decode: decoding options
    (DECODE_KEYS; default: the model's). A sampling decoder draws from the policy's own generator, seeded
    with `seed`, so an evaluation repeats exactly."""

    def __init__(self, model, H_a=None, latency=0, rtc="rtc", freeze="executed", seed=0, **decode):
        super().__init__()
        c = model.cfg
        self.model, self.H_a, self.decode = model, H_a or c.H_a, decode
        self.generator = torch.Generator(device=model.action_lo.device).manual_seed(seed)
        self.latency, self.rtc, self.freeze = latency, rtc, freeze
        self.trace = None                         # set to a list to record every denoising step
        for name, v, ok in (("rtc", rtc, ("none", "naive", "rtc")), ("freeze", freeze, ("executed", "tokens"))):
            if v not in ok:
                raise ValueError(f"{name}={v!r} is not one of {ok}")
        if not 0 <= latency <= self.H_a or (rtc != "none" and self.H_a + latency > c.H_p):
            raise ValueError(f"need 0 <= latency <= H_a and H_a + latency <= H_p; got H_a={self.H_a}, "
                             f"latency={latency}, H_p={c.H_p}")
        self.reset()

    def forward(self, batch):
        """Training: the masked block-diffusion loss of a batch (TBDVLA.loss) and its parts, for the log."""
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
        """Bins [N, latency*D_a] of the last `latency` timesteps executed from the previous chunk (for 'rtc')."""
        t0, t1, D_a = self.prev_start + self.H_a - self.latency, self.prev_start + self.H_a, self.model.cfg.D_a
        if self.freeze == "tokens":
            return self.prev_tokens[:, t0 * D_a: t1 * D_a]
        executed = normalize(self.prev_actions[:, t0: t1], self.model.action_lo, self.model.action_hi)
        return to_bins(executed, self.model.cfg.N_b).flatten(1)           # [N, latency, D_a] -> [N, latency*D_a]

    @torch.no_grad()
    def select_action(self, obs):
        """One action [N, D_a] for a batched observation, or [D_a] for a single one (state [D_s])."""
        single = obs["observation.state"].ndim == 1
        if single:
            obs = {k: ([v] if isinstance(v, str) else v) if k == "task" else v[None] if k.startswith("observation.") else v
                   for k, v in obs.items()}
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
