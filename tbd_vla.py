"""TBD-VLA: Temporal Block Diffusion for Vision-Language-Action models, the method on tensors.

A chunk of H_p future actions is written as discrete tokens in K temporal blocks of m
timesteps: the blocks left to right, the tokens of a block in parallel by masked diffusion in
n_d confidence-ordered steps. Top to bottom this is the paper's Sec. 4: tokens and the prompt
(4.1), the doubled layout and training (4.2), decoding (4.3), the network, TBDVLA. It trains
and decodes the paper's model alone: copy it as it is. Other pieces plug in through TBDVLA's
arguments (a tokenizer, prompt ids, rows to read, a commit rule, a read-out, a prior).

Dimensions (the shape comments use them):
    N    batch                 H_p  timesteps per chunk     H_a  timesteps executed per chunk
    m    timesteps per block   K    blocks per chunk, H_p / m
    D_a  action dims           D_s  state dims              N_b  bins per dimension
    B    tokens per block, m * D_a, timestep-major: (t0,d0), (t0,d1), (t1,d0), ...
    V    visual tokens         P    prefix tokens (visual + prompt)
    L    training sequence, P + 2 * K * B                   T    tokens in one pass
    C    tokens in the KV cache                             d    model width     h  heads
"""
import itertools
import math
import re
import zlib
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F


def check(ok, message):  # bad input: an error naming it, never a wrong answer
    if not ok:
        raise ValueError(message)


class Config:
    """Typed dataclass fields (JSON's lists and ints coerced), rules() checked on creation,
    to and from plain dicts (JSON, weights_only checkpoints)."""
    choices = {}

    def __post_init__(self):
        name = type(self).__name__
        for f in fields(self):
            v = getattr(self, f.name)
            want = type(f.default)
            v = tuple(v) if want is tuple and isinstance(v, list) else v
            v = float(v) if want is float and type(v) is int else v
            check(type(v) is want, f"{name}.{f.name} must be {want.__name__}, got {v!r}")
            setattr(self, f.name, v)
        problems = [msg for ok, msg in self.rules() if not ok]
        check(not problems, f"invalid {name}: " + "; ".join(problems))

    def rules(self):  # (holds, message) per constraint
        return [(getattr(self, k) in v, f"{k}={getattr(self, k)!r} is not one of {v}")
                for k, v in self.choices.items()]

    @classmethod
    def from_dict(cls, d):
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(valid))
        check(not unknown, f"unknown {cls.__name__} keys {unknown}; valid keys: {valid}")
        return cls(**d)

    def to_dict(self):
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass
class TBDConfig(Config):
    """The model's arguments: [paper] the paper's choice (its value if this one differs), [toy]
    what a small model needs: the measured Reach2D recipe, with the paper's prompt."""
    H_p: int = 16              # [paper] timesteps per chunk
    m: int = 4                 # [paper] timesteps per block
    D_a: int = 2               # [paper] action dims (the robot's)
    D_s: int = 4               # [paper] state dims (the robot's)
    N_b: int = 64              # [paper: 512] bins per dimension
    n_d: int = 2               # [paper] denoising steps per block at inference
    H_a: int = 8               # [paper: 8-12] executed timesteps per chunk
    decoding: str = "expectation"  # [paper]; 'argmax': the committed bin (its ablation)
    # inputs [toy]
    image_size: int = 32       # the vision encoder's square RGB input
    cameras: tuple = ()        # camera names, each with its own embedding; (): one camera
    vision_layers: int = 3     # stride-2 convs: (image_size / 2**vision_layers)**2 tokens
    max_text: int = 12         # instruction words, one token each
    words: tuple = ()          # the vocabulary; other words hash to unknown_buckets tokens
    unknown_buckets: int = 256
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
    choices = {"decoding": ("expectation", "argmax"), "mask_rule": ("token", "block")}

    def rules(self):  # a count < 1 fails its own rule only
        counts = [f.name for f in fields(TBDConfig) if type(f.default) is int]
        reals = {k: getattr(self, k) for k in ("target_sigma", "p_full", "p_full_first")}
        ok = all(getattr(self, n) >= 1 for n in counts)
        d, h = self.d_model, self.n_head
        names = self.cameras
        return [(getattr(self, n) >= 1, f"{n}={getattr(self, n)} must be >= 1")
                for n in counts] + super().rules() + [
            (not ok or self.H_p % self.m == 0, f"H_p={self.H_p} is not divisible by m={self.m}"),
            (self.H_a <= self.H_p, f"H_a={self.H_a} must lie in [1, H_p={self.H_p}]"),
            (self.n_d <= self.m * self.D_a, f"n_d={self.n_d} must lie in [1, B=m*D_a]"),
            (all(0 <= v < math.inf for v in reals.values()), f"{reals} must be finite, >= 0"),
            (not ok or d % 8 == 0 and d % (2 * h) == 0,
             f"d_model={d} must be divisible by 8 (GroupNorm) and by 2*n_head"),
            (not ok or self.image_size % 2 ** self.vision_layers == 0,
             "image_size must be divisible by 2**vision_layers"),
            (len(set(names)) == len(names) and all(type(n) is str and n for n in names),
             f"cameras={names} must be distinct non-empty names"),
        ]


# Tokens and the prompt (paper Sec. 4.1): MinMax, then N_b bins.

def normalize(x, lo, hi):
    """Per-dimension MinMax to [-1, 1], clipped (never wrapped); a dimension of zero width (a
    constant) reads as -1 whatever its float noise."""
    width = hi - lo
    u = 2 * (x - lo) / width.clamp_min(1e-8) - 1
    return torch.where(width > 1e-8, u, -1.0).clamp(-1, 1)


def denormalize(u, lo, hi):
    return (u + 1) / 2 * (hi - lo) + lo


def to_bins(u, N_b):
    """[-1, 1] -> bin index in [0, N_b): N_b intervals of width 2 / N_b."""
    return ((u + 1) / 2 * N_b).floor().long().clamp(0, N_b - 1)


def bin_centres(N_b):
    """Exactly N_b interval centres (linspace(-1, 1, N_b) would give the edges)."""
    return -1 + (2 * torch.arange(N_b, dtype=torch.float32) + 1) / N_b


def prompt_layout(cfg):
    """[(span, length)] of `[visual] State: .. , Task: .. , Actions: PH..` (Sec. 4.1)."""
    V = max(1, len(cfg.cameras)) * (cfg.image_size // 2 ** cfg.vision_layers) ** 2
    return [("visual", V), ("State:", 1), ("state", cfg.D_s), (", Task:", 2),
            ("task", cfg.max_text), (", Actions:", 2), ("placeholders", cfg.H_p // cfg.m)]


def one_edit(a, b):
    """b is a with one letter dropped, added or changed, or two neighbours swapped."""
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    swapped = len(a) > i + 1 and a[i:i + 2] == b[i:i + 2][::-1] and a[i + 2:] == b[i + 2:]
    return a != b and (a[i + 1:] in (b[i:], b[i + 1:]) or a[i:] == b[i + 1:] or swapped)


class Tokenizer:
    """Vocabulary: [unknown-word buckets | prompt words + cfg.words | N_b bins | ABSENT MASK
    PAD PH | query tokens]; bin b is token bin0 + b; ABSENT is the value "not there". In a
    prompt builder's layout, each span beyond the paper's is learned query tokens (one per
    position), or MASK where `blank` names it (an answer filled in later): fill = {span: ids}."""
    PROMPT_WORDS = ("State:", ",", "Task:", "Actions:")

    def __init__(self, cfg, layout=None, blank=()):
        self.cfg = cfg
        sizes = prompt_layout(cfg) if layout is None else layout
        ends = itertools.accumulate(n for _, n in sizes)
        self.spans = {name: slice(end - n, end) for (name, n), end in zip(sizes, ends)}
        words = [w for w in cfg.words if w not in self.PROMPT_WORDS]
        self.words = list(self.PROMPT_WORDS) + words
        self.word_id = {w: cfg.unknown_buckets + i for i, w in enumerate(self.words)}
        self.bin0 = cfg.unknown_buckets + len(self.words)
        self.ABSENT = self.bin0 + cfg.N_b
        self.MASK = self.ABSENT + 1
        self.PAD = self.ABSENT + 2
        self.PH = self.ABSENT + 3  # the action placeholder
        added = [(s, n) for s, n in sizes if s not in dict(prompt_layout(cfg))]
        self.fill = {s: [self.MASK] * n for s, n in added if s in blank}
        self.vocab_size = self.PH + 1
        for s, n in added:
            if s not in blank:
                self.fill[s] = list(range(self.vocab_size, self.vocab_size + n))
                self.vocab_size += n

    def bin_token(self, bins):
        return bins + self.bin0

    @staticmethod
    def words_of(text):
        """Words as encode_text reads them: lower case, no punctuation, "don't" one word."""
        return re.findall(r"[^\W_]+(?:'[^\W_]+)?", text.lower())

    def encode_text(self, text):
        """One token per word. A word one edit from exactly one known word of >= 3 letters reads
        as it (a typo); other unknown words share unknown_buckets tokens by crc32."""
        ids = []
        for w in self.words_of(text):
            typo = [k for k in self.cfg.words if len(k) >= 3 and one_edit(k, w)]
            near = [w] if w in self.word_id else typo
            bucket = zlib.crc32(w.encode()) % self.cfg.unknown_buckets
            ids.append(self.word_id[near[0]] if len(near) == 1 else bucket)
        return ids

    def prompt_ids(self, state_bins, tasks):
        """Token ids [N, P - V] of the prompt, span by span: state_bins [N, D_s], N tasks."""
        c = self.cfg
        w = self.word_id
        rows = []
        for sb, task in zip(state_bins.tolist(), tasks):
            check(isinstance(task, str), f"task must be a string, got {task!r}")  # "" may be
            text = self.encode_text(task)
            check(len(text) <= c.max_text, f"instruction {task!r} is {len(text)} words, "
                  f"more than TBDConfig.max_text={c.max_text}")
            parts = {"State:": [w["State:"]], "state": [self.bin_token(b) for b in sb],
                     ", Task:": [w[","], w["Task:"]],
                     "task": text + [self.PAD] * (c.max_text - len(text)),
                     ", Actions:": [w[","], w["Actions:"]],
                     "placeholders": [self.PH] * (c.H_p // c.m), **self.fill}
            rows.append([i for k in self.spans if k != "visual" for i in parts[k]])
        return torch.tensor(rows, dtype=torch.long, device=state_bins.device)


# The doubled layout (Sec. 4.2, Fig. 2B): [prefix | clean stream | noisy stream].

def block_diffusion_mask(prefix_len, num_blocks, block_len):
    """Attention mask (L, L), True = may attend, over [prefix | K clean slots | K noisy slots]:
    - prefix -> prefix: causal, like the VLM backbone, and no action slot
    - clean slot j -> prefix and clean slots <= j (bidirectional inside a slot)
    - noisy slot k -> prefix, clean slots <= k (anchor + x0[0..k-1]) and noisy slot k itself"""
    P = prefix_len
    KB = num_blocks * block_len
    i = torch.arange(P + 2 * KB)
    is_prefix = i < P
    is_clean = (i >= P) & (i < P + KB)
    is_noisy = i >= P + KB
    slot = torch.where(is_prefix, -1, ((i - P) % KB) // block_len)  # each index's slot
    q = i[:, None]
    k = i[None, :]
    causal = is_prefix[:, None] & is_prefix[None, :] & (k <= q)
    to_prefix = ~is_prefix[:, None] & is_prefix[None, :]
    to_clean = ~is_prefix[:, None] & is_clean[None, :] & (slot[None, :] <= slot[:, None])
    same_noisy = is_noisy[:, None] & is_noisy[None, :] & (slot[None, :] == slot[:, None])
    return causal | to_prefix | to_clean | same_noisy


def layout_positions(prefix_len, num_blocks, block_len):
    """RoPE positions (L,): clean and noisy slot k share P + k*B + j (see temporal_shift)."""
    clean = prefix_len + torch.arange(num_blocks * block_len)
    return torch.cat([torch.arange(prefix_len), clean, clean])


def temporal_shift(x0, block_len, anchor_id):
    """The temporal-level token shift (Sec. 4.2): tokens [N, K*B] -> [N, K*B]. Noisy block k
    predicts x0[k] from x0[0..k-1], as the backbone's next-token view expects: the clean
    stream is [anchor | x0 without its last block], the anchor a block of MASK (the chunk's
    BOS), and clean and noisy slot k share positions."""
    anchor = torch.full_like(x0[:, :block_len], anchor_id)
    return torch.cat([anchor, x0[:, :-block_len]], dim=1)


# Training (Sec. 4.2): the forward process and the masked cross-entropy.

def uniform(shape, generator, device):
    """U(0, 1) from `generator` (drawn on its device, then moved), or the global RNG."""
    on = generator.device if generator is not None else device
    return torch.rand(*shape, generator=generator, device=on).to(device)


def mask_tokens(x0, block_len, mask_id, rule="block", p_full=0.25, p_full_first=0.5,
                generator=None):
    """Forward process (Eq. 1): mask token i of block k with probability t; x0 [N, K*B] ->
    (xt, masked) [N, K*B]. 'token': t_{k,i} ~ U(0, 1), the paper's. 'block': one t_k per
    block, fully masked with probability p_full (block 0: also p_full_first), as at inference."""
    N, KB = x0.shape
    K = KB // block_len
    if rule == "token":
        t = uniform((N, K, block_len), generator, x0.device)
    else:
        check(rule == "block", f"unknown mask rule {rule!r}")
        full = uniform((N, K, 1), generator, x0.device) < p_full
        full[:, 0] |= uniform((N, 1), generator, x0.device) < p_full_first
        t = torch.where(full, torch.ones(()), uniform((N, K, 1), generator, x0.device))
    masked = uniform((N, K, block_len), generator, x0.device) < t
    masked = masked.view(N, KB)  # [N, K, B] -> [N, K*B]
    return torch.where(masked, torch.full_like(x0, mask_id), x0), masked


def soft_bin_targets(u, N_b, sigma):
    """Targets [..., N_b] for u [...] in [-1, 1]: a Gaussian's mass per bin (HL-Gauss, width
    sigma bins), as one-hot treats a near miss like a far one; sigma = 0: one-hot (the paper)."""
    if sigma == 0:
        return F.one_hot(to_bins(u, N_b), N_b).float()
    x = (u.float().clamp(-1, 1) + 1) / 2 * N_b  # in bin units: bin i is [i, i + 1)
    edges = torch.arange(N_b + 1, device=u.device, dtype=torch.float32)
    cdf = torch.special.ndtr((edges - x[..., None]) / sigma)  # [..., N_b + 1]
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)


def masked_cross_entropy(logits, target, masked, reduction="mean"):
    """The paper's loss: cross-entropy over the masked tokens only (0 if none). logits [N, T, C];
    target [N, T] ids or [N, T, C] probs; masked [N, T]. reduction='none': per sample, [N]."""
    ce = F.cross_entropy(logits.flatten(0, 1), target.flatten(0, 1), reduction="none")
    ce = ce.view(masked.shape) * masked  # [N*T] -> [N, T]
    if reduction == "none":
        return ce.sum(1) / masked.sum(1).clamp_min(1)
    return ce.sum() / masked.sum().clamp_min(1)


# Decoding (Sec. 4.3): confidence-ordered commits and expectation decoding.

def commit_count(remaining, steps_left):
    """ceil(remaining / steps_left) tokens this step; the last step commits all."""
    return -(-remaining // steps_left)


def confidence_commit(probs, masked, n):
    """Commit the n most confident masked tokens: probs [N, B, N_b], masked [N, B] -> (commit
    [N, B], bins [N, B]). Confidence is the top bin's probability: the paper's "higher-logit"
    orders a token's bins alike, and probabilities of two tokens compare on one scale."""
    conf, bins = probs.max(-1)
    top = conf.masked_fill(~masked, -float("inf")).topk(n, dim=1).indices
    return torch.zeros_like(masked).scatter_(1, top, True) & masked, bins


def expectation_decode(probs, centres):
    """a = sum_x p(x) c(x) over the N_b bins (Sec. 4.3): probs [..., N_b] -> [...]."""
    return probs @ centres


class KVCache:
    """The prefix KV cache (Sec. 4.3): per layer the keys and values [N, h, C, hd] of the C
    tokens at layout indices `idx`. Written ahead: a token it lacks (the prefix, a committed
    block) is staged and runs with the next pass's query, so no pass only writes."""

    def __init__(self, n_layer):
        self.k = [None] * n_layer
        self.v = [None] * n_layer
        self.idx = []
        self.staged = ([], [])  # (layout indices, embeddings [N, n, d] each)

    def stage(self, idx, x):
        self.staged = (self.staged[0] + list(idx), self.staged[1] + [x])

    def take_staged(self):
        staged, self.staged = self.staged, ([], [])
        return staged

    def append(self, layer, k, v):
        """The cached keys and values, then k, v [N, h, T, hd]: [N, h, C + T, hd] each."""
        if self.k[layer] is not None:
            k = torch.cat([self.k[layer], k], 2)
            v = torch.cat([self.v[layer], v], 2)
        self.k[layer], self.v[layer] = k, v
        return k, v

    def roll_back(self, layer, n):
        """Drop the last n keys and values of a layer (a query's: they stay out)."""
        keep = self.k[layer].shape[2] - n
        self.k[layer] = self.k[layer][:, :, :keep]
        self.v[layer] = self.v[layer][:, :, :keep]


# The network: a conv stem, a pre-norm transformer with RoPE and the boolean mask.

def bin_embedding_init(N_b, d, std=0.02):
    """Initial bin embeddings [N_b, d]: Fourier features of the centre, so that neighbouring
    bins start alike and a state near bin x raises its neighbours too."""
    freq = torch.logspace(0, math.log10(N_b / 4), d // 2) * math.pi / 2
    ang = bin_centres(N_b)[:, None] * freq[None]  # [N_b, d/2]
    return torch.cat([ang.cos(), ang.sin()], 1) * std * math.sqrt(2)  # norm std * sqrt(d)


def rope_angles(pos, hd):
    """(cos, sin) [T, 1, hd] of RoPE at pos [T]; sin carries the sign (rotate-half)."""
    i = torch.arange(0, hd, 2, device=pos.device, dtype=torch.float32)
    freq = 1.0 / (10000 ** (i / hd))
    ang = pos.to(torch.float32)[:, None] * freq[None]  # [T, hd/2]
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
        """x [N, T, d], mask [T, C + T] (cached keys first); the first n_write join the cache;
        out: the rows that query (default all)."""
        N, T, d = x.shape
        qkv = self.qkv(x).view(N, T, 3, self.h, d // self.h)  # [N, T, 3 * d] -> per head
        q, k, v = qkv.unbind(2)  # [N, T, h, hd]
        q = rope(q, rot)
        if out is not None:
            q = q[:, out]
            mask = mask[out]
        q = q.transpose(1, 2)  # -> [N, h, T, hd]
        k = rope(k, rot).transpose(1, 2)
        v = v.transpose(1, 2)
        if cache is not None:
            k, v = cache.append(layer, k, v)
            cache.roll_back(layer, T - n_write)
        if q.device.type == "cpu" and torch.is_autocast_enabled("cpu"):  # its bf16 backward is
            with torch.autocast("cpu", enabled=False):  # slow on a CPU: fp32
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(),
                                                   attn_mask=mask)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        y = y.transpose(1, 2).reshape(N, q.shape[2], d)  # [N, h, T, hd] -> [N, T, d]
        return self.proj(y)


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg.d_model
        self.n1 = nn.RMSNorm(d)
        self.n2 = nn.RMSNorm(d)
        self.attn = Attention(cfg)
        self.mlp = nn.Sequential(nn.Linear(d, cfg.mlp_ratio * d), nn.GELU(),
                                 nn.Linear(cfg.mlp_ratio * d, d))

    def forward(self, x, rot, mask, cache=None, layer=0, n_write=0, out=None):
        """x [N, T, d] -> [N, T, d], or [N, len(out), d]: only the rows `out` go on."""
        res = x if out is None else x[:, out]
        x = res + self.attn(self.n1(x), rot, mask, cache, layer, n_write, out)
        return x + self.mlp(self.n2(x))


class VisionEncoder(nn.Module):
    """Stride-2 convs over RGB and x, y, a token per cell of the last map. Centring and
    GroupNorm keep small objects from drowning in the background."""

    def __init__(self, cfg):
        super().__init__()
        widths = [min(32 * 2 ** i, cfg.d_model) for i in range(cfg.vision_layers - 1)]
        chans = [5] + widths + [cfg.d_model]
        layers = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GroupNorm(8, b), nn.GELU()]
        self.net = nn.Sequential(*layers[:-2])
        g = torch.linspace(-1, 1, cfg.image_size)
        grid = torch.stack(torch.meshgrid(g, g, indexing="ij"))
        self.register_buffer("coords", grid, False)

    def forward(self, x):
        """x [N, 3, S, S] in [0, 1] -> visual tokens [N, (S / 2**vision_layers)**2, d]."""
        x = x.to(self.coords.dtype)
        x = (x - x.mean((2, 3), keepdim=True)) * 4
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        return self.net(x).flatten(2).transpose(1, 2)  # [N, d, h', w'] -> [N, V, d]


# The model: the layout's buffers, the network, training and decoding.

class TBDVLA(nn.Module):
    """The paper's model. tokenizer: a prompt builder's (default: the paper's prompt)."""

    def __init__(self, cfg, tokenizer=None):
        super().__init__()
        self.cfg = cfg
        self.tok = Tokenizer(cfg) if tokenizer is None else tokenizer
        self.B = cfg.m * cfg.D_a
        self.K = cfg.H_p // cfg.m
        self.spans = self.tok.spans
        self.P = self.spans["placeholders"].stop
        self.L = self.P + 2 * self.K * self.B
        V, d = self.tok.vocab_size, cfg.d_model
        self.vision = VisionEncoder(cfg)  # shared by the cameras
        self.embed = nn.Embedding(V, d)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.norm = nn.RMSNorm(d)
        self.head = nn.Linear(d, V, bias=False)
        self.apply(self._init)
        if cfg.cameras:  # which camera a visual token comes from
            self.camera = nn.Parameter(torch.randn(len(cfg.cameras), d) * 0.02)
        self.head.weight = self.embed.weight  # tied: reading a bin and writing it agree
        bins = self.tok.bin_token(torch.arange(cfg.N_b))
        with torch.no_grad():
            self.embed.weight[bins] = bin_embedding_init(cfg.N_b, d)
        for name, n in (("state", cfg.D_s), ("action", cfg.D_a)):  # set_stats
            self.register_buffer(f"{name}_lo", torch.full((n,), -1.0))
            self.register_buffer(f"{name}_hi", torch.full((n,), 1.0))
        self.register_buffer("stats_set", torch.tensor(False))
        mask = block_diffusion_mask(self.P, self.K, self.B)
        self.register_buffer("attn_mask", mask, False)
        self.register_buffer("pos", layout_positions(self.P, self.K, self.B), False)
        self.register_buffer("centres", bin_centres(cfg.N_b), False)
        self.register_buffer("bin_tokens", bins, False)

    @staticmethod
    def _init(mod):
        if isinstance(mod, (nn.Linear, nn.Embedding)):
            nn.init.normal_(mod.weight, std=0.02)
            if getattr(mod, "bias", None) is not None:
                nn.init.zeros_(mod.bias)

    def set_stats(self, state_lo, state_hi, action_lo, action_hi):
        """Per-dimension MinMax ranges of tokenization; they travel in the checkpoint."""
        names = ("state_lo", "state_hi", "action_lo", "action_hi")
        for name, v in zip(names, (state_lo, state_hi, action_lo, action_hi)):
            v = torch.as_tensor(v, dtype=torch.float32)
            buf = getattr(self, name)
            ok = v.shape == buf.shape and torch.isfinite(v).all()
            check(ok, f"stats {name} must be finite, shape {list(buf.shape)}: {v.tolist()}")
            buf.copy_(v)
        ok = (self.state_lo <= self.state_hi).all() and (self.action_lo <= self.action_hi).all()
        check(ok, "stats: a min exceeds its max")
        self.stats_set.fill_(True)

    def bin_logits(self, h, tokens=None):
        """fp32 logits over `tokens` (default: the N_b bins) of hidden states [..., d]."""
        tokens = self.bin_tokens if tokens is None else tokens
        return F.linear(h, self.head.weight[tokens]).float()

    def slot(self, k, noisy=False):
        """Layout indices of clean block slot k (noisy=True: of the noisy stream)."""
        start = self.P + (self.K * noisy + k) * self.B
        return list(range(start, start + self.B))

    def blk(self, k):  # block k's tokens in a chunk's K*B
        return slice(k * self.B, (k + 1) * self.B)

    def prompt_ids(self, state, tasks):
        """The prompt's ids [N, P - V] (Sec. 4.1): state [N, D_s] binned, N tasks."""
        c = self.cfg
        ok = state.shape == (len(tasks), c.D_s) and torch.isfinite(state).all()
        check(ok, f"observation.state must be finite [N={len(tasks)}, D_s={c.D_s}], "
              f"got {list(state.shape)} (NaN or inf?)")
        u = normalize(state.float(), self.state_lo, self.state_hi)
        return self.tok.prompt_ids(to_bins(u, c.N_b), tasks)

    def embed_prefix(self, images, state, tasks, ids=None):
        """Prefix embeddings [N, P, d]: each camera's visual tokens (and its embedding), then
        the prompt's ids (default prompt_ids). images: one float [N, 3, S, S] in [0, 1] per
        camera; state [N, D_s]; N tasks."""
        c = self.cfg
        want = (len(tasks), 3, c.image_size, c.image_size)
        ok = [x.shape == want and x.is_floating_point() for x in images]
        got = [(x.dtype, list(x.shape)) for x in images]
        check(len(images) == max(1, len(c.cameras)) and all(ok),
              f"images must be one float {list(want)} per camera {c.cameras}, got {got}")
        ids = self.prompt_ids(state, tasks) if ids is None else ids
        visual = [self.vision(x) + (self.camera[i] if c.cameras else 0)
                  for i, x in enumerate(images)]
        return torch.cat(visual + [self.embed(ids)], 1)

    def forward(self, x, idx=None, cache=None, n_write=0, out=None):
        """States [N, T, d] of layout tokens idx (default: all L), embeddings x [N, T, d], under
        block_diffusion_mask; the first n_write join the cache; out: the rows returned."""
        idx = list(range(x.shape[1])) if idx is None else idx
        keys = (cache.idx if cache is not None else []) + idx
        rot = rope_angles(self.pos[idx], self.cfg.d_model // self.cfg.n_head)
        mask = self.attn_mask[idx][:, keys]  # [T, C + T]
        for i, layer in enumerate(self.blocks):
            last = i == len(self.blocks) - 1
            x = layer(x, rot, mask, cache, i, n_write, out if last else None)
        if cache is not None and n_write:
            cache.idx = cache.idx + idx[:n_write]
        return self.norm(x)

    # ---- training (paper Sec. 4.2) ----
    def action_tokens(self, action, is_pad=None):
        """action [N, H_p, D_a] -> (u [N, K*B] in [-1, 1], tokens x0, pad or None). is_pad
        [N, H_p] (LeRobot's) marks steps past the episode's end: MASK there, and no loss."""
        c = self.cfg
        check(action.ndim == 3 and action.shape[1:] == (c.H_p, c.D_a),
              f"action must be [N, H_p={c.H_p}, D_a={c.D_a}], got {list(action.shape)}")
        if is_pad is not None:
            ok = is_pad.dtype == torch.bool and is_pad.shape == action.shape[:2]
            check(ok, f"action_is_pad must be bool [N, H_p={c.H_p}], got {is_pad.dtype} "
                  f"{list(is_pad.shape)}")
            action = action.masked_fill(is_pad[..., None], 0.0)  # never an input or a label
        check(torch.isfinite(action).all(), "action contains NaN or inf")
        u = normalize(action, self.action_lo, self.action_hi)
        u = u.reshape(action.shape[0], -1)  # [N, H_p, D_a] -> [N, K*B]
        x0 = self.tok.bin_token(to_bins(u, c.N_b))
        if is_pad is None:
            return u, x0, None
        pad = is_pad.to(x0.device).repeat_interleave(c.D_a, 1)  # [N, H_p] -> [N, K*B]
        return u, x0.masked_fill(pad, self.tok.MASK), pad

    def loss(self, images, state, tasks, action, is_pad=None, generator=None,
             reduction="mean", ids=None, read=(), mask=None):
        """Masked block-diffusion training over the doubled layout, all K blocks in one pass
        (Sec. 4.2). ids: the prompt's (embed_prefix); read: prompt spans whose states come
        back as 'hidden' [N, rows, d]; mask: x0 -> (x_t, masked), the forward process
        (default mask_tokens). reduction='none': per sample."""
        c = self.cfg
        u, x0, pad = self.action_tokens(action, is_pad)
        if mask is None:
            noisy, masked = mask_tokens(x0, self.B, self.tok.MASK, c.mask_rule, c.p_full,
                                        c.p_full_first, generator)
        else:
            noisy, masked = mask(x0)
        if pad is not None:
            masked = masked & ~pad
        clean = temporal_shift(x0, self.B, self.tok.MASK)
        prefix = self.embed_prefix(images, state, tasks, ids)
        x = torch.cat([prefix, self.embed(clean), self.embed(noisy)], 1)  # [N, L, d]
        rows = [i for n in read for i in range(self.L)[self.spans[n]]]
        rows += range(self.L - self.K * self.B, self.L)  # and the noisy stream
        h = self.forward(x, out=torch.tensor(rows, device=x.device))  # [N, rows, d]
        n_read = len(rows) - self.K * self.B
        out = self.action_loss(h[:, n_read:], u, masked, reduction)
        return {**out, "hidden": h[:, :n_read]} if read else out

    def action_loss(self, h, u, masked, reduction="mean"):
        """The loss after Eq. 1 on the noisy stream's h [N, K*B, d] (and per block)."""
        target = soft_bin_targets(u, self.cfg.N_b, self.cfg.target_sigma)  # [N, K*B, N_b]
        logits = self.bin_logits(h)  # [N, K*B, N_b]
        loss = masked_cross_entropy(logits, target, masked, reduction)
        with torch.no_grad():
            per_block = [masked_cross_entropy(logits[:, b], target[:, b], masked[:, b])
                         for b in map(self.blk, range(self.K))]
        return {"loss": loss, "action_loss": loss, "block_loss": torch.stack(per_block)}

    # ---- inference (paper Sec. 4.3) ----
    @torch.no_grad()
    def decode_chunk(self, images, state, tasks, horizon=None, frozen=None, n_d=None,
                     decoding=None, use_cache=True, prefix=None, cache=None, prior=None,
                     commit=confidence_commit, read_out=None):
        """The first `horizon` timesteps of a chunk (Sec. 4.3). For each of ceil(horizon / m)
        blocks: fill it with MASK, commit its tokens by confidence in n_d passes, then add
        its keys and values to the cache. frozen [N, F]: the first F tokens' bins, kept (hard
        in-painting). use_cache=False: recompute all (the reference). Others may give the
        prefix [N, P, d] with a cache holding its start, a prior [N, F', N_b] added to the
        logits, commit(probs, masked, n) and read_out(probs, bins) -> u.
        -> dict(actions [N, K_exec*m, D_a], tokens, probs at commit, passes, trace)"""
        c = self.cfg
        n_d = c.n_d if n_d is None else n_d
        horizon = c.H_a if horizon is None else horizon
        check(1 <= horizon <= c.H_p, f"horizon={horizon} must lie in [1, H_p={c.H_p}]")
        check(type(n_d) is int and 1 <= n_d <= self.B, f"n_d={n_d} must lie in [1, B]")
        if prefix is None:
            prefix = self.embed_prefix(images, state, tasks)
        bins, probs, prior = self.empty_chunk(prefix, -(-horizon // c.m), frozen, prior)
        if use_cache:  # the prefix past what the cache holds, and the anchor
            cache = KVCache(len(self.blocks)) if cache is None else cache
            cache.stage(range(len(cache.idx), self.P), prefix[:, len(cache.idx):])
            anchor = torch.full_like(bins[:, :self.B], self.tok.MASK)
            cache.stage(self.slot(0), self.embed(anchor))
        trace = []
        for k in range(bins.shape[1] // self.B):
            blk = self.blk(k)
            for s in range(n_d):
                masked = bins[:, blk] < 0  # [N, B]
                remaining = int(masked[0].sum())
                if remaining == 0:  # a fully frozen block costs no pass
                    break
                ids = torch.where(masked, self.tok.MASK, self.tok.bin_token(bins[:, blk]))
                logits = self.denoise(self.embed(ids), k, prefix, bins, cache if use_cache
                                      else None)  # [N, B, N_b]
                p = (logits if prior is None else logits + prior[:, blk]).softmax(-1)
                take, best = commit(p, masked, commit_count(remaining, n_d - s))
                bins[:, blk] = torch.where(take, best, bins[:, blk])
                probs[:, blk] = torch.where(take[..., None], p, probs[:, blk])
                trace.append({"block": k, "step": s, "tokens": bins.clone(),
                              "logits": logits})
            if use_cache and blk.stop < bins.shape[1]:  # block k becomes clean slot k+1
                cache.stage(self.slot(k + 1), self.embed(self.tok.bin_token(bins[:, blk])))
        actions = self.read_actions(probs, bins, decoding, read_out)
        return {"actions": actions, "tokens": bins, "probs": probs, "passes": len(trace),
                "trace": trace}

    def empty_chunk(self, prefix, K_exec, frozen, prior):
        """bins [N, K_exec*B] (-1: masked) and probs [N, K_exec*B, N_b], frozen [N, F] the
        first F one-hot (hard in-painting, Sec. 4.3); the prior padded to [N, K_exec*B, N_b]."""
        N, KB, N_b = prefix.shape[0], K_exec * self.B, self.cfg.N_b
        bins = torch.full((N, KB), -1, dtype=torch.long, device=prefix.device)
        probs = torch.zeros(N, KB, N_b, device=prefix.device)
        if frozen is not None and frozen.shape[1]:
            F_ = frozen.shape[1]
            ok = frozen.shape[0] == N and F_ % self.cfg.D_a == 0 and F_ <= KB
            check(ok and frozen.min() >= 0 and frozen.max() < N_b, f"frozen must be [N={N}, F] "
                  f"bins in [0, N_b), F a multiple of D_a and <= {KB}")
            bins[:, :F_] = frozen
            probs[:, :F_] = F.one_hot(frozen, N_b).float()
        if prior is not None:  # [N, F', N_b] -> [N, K_exec*B, N_b]
            check(prior.shape[1] <= KB, f"frozen must be <= {KB} tokens, a prior's too")
            prior = F.pad(prior, (0, 0, 0, KB - prior.shape[1]))
        return bins, probs, prior

    def denoise(self, query, k, prefix, bins, cache):
        """Logits [N, B, N_b] of noisy block k's query [N, B, d]: by the cache, what it has
        staged running first, or recomputed from the prefix and the committed blocks."""
        idx = self.slot(k, noisy=True)
        rows = slice(-self.B, None)  # only the query's rows
        if cache is not None:
            staged_idx, staged_x = cache.take_staged()
            x = torch.cat(staged_x + [query], 1)
            h = self.forward(x, staged_idx + idx, cache, len(staged_idx), out=rows)
            return self.bin_logits(h)
        ids = self.tok.bin_token(bins[:, :(k + 1) * self.B])
        clean = self.embed(temporal_shift(ids, self.B, self.tok.MASK))
        idx = list(range(self.P + (k + 1) * self.B)) + idx
        x = torch.cat([prefix, clean, query], 1)
        return self.bin_logits(self.forward(x, idx, out=rows))

    def read_actions(self, probs, bins, decoding=None, read_out=None):
        """Actions [N, K_exec*m, D_a] of a chunk: the expectation over each token's bins
        (Sec. 4.3), 'argmax' the committed bin's centre, or read_out(probs, bins)."""
        decoding = self.cfg.decoding if decoding is None else decoding
        options = TBDConfig.choices["decoding"]
        check(decoding in options, f"decoding={decoding!r} is not one of {options}")
        centres = self.centres.float()
        if read_out is not None:
            u = read_out(probs, bins)
        elif decoding == "expectation":
            u = expectation_decode(probs, centres)
        else:
            u = centres[bins]
        u = u.view(u.shape[0], -1, self.cfg.D_a)  # [N, K_exec*B] -> [N, K_exec*m, D_a]
        return denormalize(u, self.action_lo, self.action_hi)
