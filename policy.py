"""TBD-VLA behind LeRobot's policy interface: the runtime around the method in tbd_vla.py.

    policy = TBDPolicy(TBDVLA(TBDConfig(D_s=14, D_a=7, cameras=("top", "wrist"), words=words)))
    policy.set_stats(dataset.meta.stats)         # normalized_by=... behind LeRobot's normalizer
    loss, logs = policy(batch)                   # training; policy.select_action(obs) at run time

TBDPolicy(model, grounding) runs a model with tbd_grounding.py's part; decoding options of
tbd_variants.py (decoding='mode', temperature, soft) are passed as keywords.

Batch keys: 'observation.image' or 'observation.images.<camera>', 'observation.state', 'task',
'action' [N, H_p, D_a] (delta_timestamps={'action': [i / fps for i in range(H_p)]} in LeRobot)
and 'action_is_pad'. Imports: torch, the standard library, tbd_vla and tbd_variants.
"""
import math
import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from tbd_variants import decoder_options, given_prefix_mask
from tbd_vla import Tokenizer, check, normalize, prompt_layout, to_bins

DECODE_OPTIONS = ("n_d", "decoding", "mode_window", "temperature", "soft", "goal", "use_cache")
NORMALIZED_BY = (None, "MIN_MAX", "MEAN_STD")
IMAGE_FITS = ("pad", "squash")


def prepare_image(image, size, key="observation.image", fit="pad"):
    """uint8 [N, H, W, 3] or [N, 3, H, W], or float [N, 3, H, W] in [0, 1] -> float32
    [N, 3, size, size] in [0, 1]; another size is resized (cell means when shrinking, bilinear
    when growing). fit: a non-square image is first padded with black to a centred square
    ('pad', the aspect ratio kept, as LeRobot's VLAs do) or squashed ('squash')."""
    if fit not in IMAGE_FITS:
        raise ValueError(f"image fit={fit!r} is not one of {IMAGE_FITS}")
    shape = list(getattr(image, "shape", []))
    if not isinstance(image, torch.Tensor) or image.ndim != 4:
        got = getattr(image, "dtype", type(image).__name__)
        raise ValueError(f"{key} must be a tensor [N, H, W, 3] or [N, 3, H, W], got {got} {shape}")
    if image.dtype == torch.uint8:
        if 3 not in (image.shape[1], image.shape[3]):
            raise ValueError(f"{key}: a uint8 image must be RGB [N, H, W, 3] or [N, 3, H, W]: "
                             f"{shape}")
        if image.shape[3] == 3:
            image = image.permute(0, 3, 1, 2)                  # [N, H, W, 3] -> [N, 3, H, W]
        x = image.to(torch.float32) / 255.0
    elif image.is_floating_point():
        if image.shape[1] != 3:
            raise ValueError(f"{key}: a float image must be channels-first [N, 3, H, W]: {shape}")
        if not torch.isfinite(image).all():
            raise ValueError(f"{key} contains NaN or inf")
        if image.min() < 0 or image.max() > 1:
            raise ValueError(f"{key}: a float image must lie in [0, 1], got [{image.min():.3g}, "
                             f"{image.max():.3g}] (divide 0-255 floats by 255)")
        x = image.to(torch.float32)
    else:
        raise ValueError(f"{key} must be uint8 or floating point, got {image.dtype}")
    if tuple(x.shape[2:]) == (size, size):
        return x
    H, W = x.shape[2:]
    if fit == "pad" and H != W:
        top = (max(H, W) - H) // 2
        left = (max(H, W) - W) // 2
        x = F.pad(x, (left, max(H, W) - W - left, top, max(H, W) - H - top))   # -> [N, 3, S, S]
    if min(x.shape[2:]) >= size:
        return F.interpolate(x, size=(size, size), mode="area")
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)


def model_inputs(model, batch, fit="pad"):
    """A LeRobot batch -> the model's (images, one per camera; state [N, D_s]; N tasks)."""
    keys = [f"observation.images.{n}" for n in model.cfg.cameras] or ["observation.image"]
    missing = [k for k in keys + ["observation.state", "task"] if k not in batch]
    if missing:
        raise ValueError(f"the batch lacks {missing}; this model reads {keys}, 'observation.state' "
                         f"and 'task'; it holds {sorted(batch)}")
    images = [prepare_image(batch[k], model.cfg.image_size, k, fit) for k in keys]
    state = batch["observation.state"]
    if not torch.is_tensor(state):
        raise ValueError(f"observation.state must be a tensor, got {type(state).__name__}")
    tasks = [batch["task"]] * len(state) if isinstance(batch["task"], str) else list(batch["task"])
    return images, state, tasks


def model_loss(model, batch, reduction="mean", generator=None, fit="pad", grounding=None):
    """The loss of a batch: TBDVLA.loss, or the grounding part's around it (labels 'ground.*'
    or, from LeRobot's processors, which pass only observation keys on, 'observation.ground.*');
    'action.prefix_steps' [N]: training-time RTC's given timesteps (tbd_variants.py)."""
    labels = {k.removeprefix("observation."): v for k, v in batch.items()
              if k.removeprefix("observation.").startswith("ground.")}
    steps = batch.get("action.prefix_steps", batch.get("observation.action.prefix_steps"))
    mask = None if steps is None else given_prefix_mask(model, steps, generator)
    args = (*model_inputs(model, batch, fit), batch["action"], batch.get("action_is_pad"))
    if grounding is None:
        return model.loss(*args, generator=generator, reduction=reduction, mask=mask)
    return grounding.loss(model, *args, labels, generator, reduction, mask=mask)


def fit_of(x, lo, hi):
    """How x [M, D] fits the range [lo, hi]: (share of values outside it, the widest span of a
    dimension as a share of its range)."""
    width = (hi - lo).clamp_min(1e-8)
    outside = ((x < lo - 1e-3 * width) | (x > hi + 1e-3 * width)).float().mean().item()
    return outside, ((x.amax(0) - x.amin(0)) / width).max().item()


def task_words(tasks):
    """The word vocabulary (TBDConfig.words) of a dataset's task strings."""
    return tuple(sorted({w for t in tasks for w in Tokenizer.words_of(str(t))}))


def lerobot_ranges(stats, normalized_by=None):
    """(state_lo, state_hi, action_lo, action_hi) from LeRobot's dataset_stats, in the space the
    values arrive in: raw (None), after MIN_MAX ([-1, 1]) or after MEAN_STD ((x - mean) / std)."""
    if normalized_by not in NORMALIZED_BY:
        raise ValueError(f"normalized_by={normalized_by!r} is not one of {NORMALIZED_BY}")
    need = ("min", "max") + (("mean", "std") if normalized_by == "MEAN_STD" else ())
    ranges = []
    for key in ("observation.state", "action"):
        s = stats.get(key) if isinstance(stats, dict) else None
        if not isinstance(s, dict) or any(q not in s for q in need):
            held = sorted(stats) if isinstance(stats, dict) else type(stats).__name__
            raise ValueError(f"dataset stats must hold {key!r}: {need}; got {held}")
        q = {n: torch.as_tensor(s[n], dtype=torch.float32).flatten().cpu() for n in need}
        if normalized_by == "MEAN_STD":                 # where min and max land, as LeRobot maps
            q = {n: (q[n] - q["mean"]) / (q["std"] + 1e-8) for n in ("min", "max")}
        if normalized_by == "MIN_MAX":
            q = {n: torch.full_like(q[n], v) for n, v in (("min", -1.0), ("max", 1.0))}
        ranges += [q["min"], q["max"]]
    return ranges


def warmup_stable_decay(it, total, warmup, decay, peak, floor):
    """The learning rate of step `it` of `total`: linear warmup over `warmup` steps, constant,
    then a cosine to `floor` over the last `decay` steps (0: all after the warmup)."""
    if it < warmup:
        return peak * (it + 1) / warmup
    span = decay or total - warmup
    frac = min(1.0, max(0.0, it - (total - span)) / max(1, span))
    return floor + 0.5 * (1 + math.cos(math.pi * frac)) * (peak - floor)


class TBDPolicy(nn.Module):
    """A TBDVLA behind LeRobot's PreTrainedPolicy methods: forward(batch, reduction) -> (loss,
    logs), select_action(obs) from a queue of H_a, predict_action_chunk(obs) -> [N, H_p, D_a],
    reset(), get_optim_params(), save_pretrained(dir), from_pretrained(dir). Real-time chunking
    (paper Sec. 4.3) as a deployed robot runs it: a chunk takes `latency` steps to compute, so
    the next one starts when `latency` queued actions are left, which run meanwhile. rtc: 'none'
    executes the new chunk from index 0; 'naive' from index `latency`; 'rtc' also freezes those
    actions as its first timesteps (hard in-painting): the executed values' bins (freeze=
    'executed') or the previous chunk's tokens ('tokens'). grounding: tbd_grounding.py's part
    (None: the paper's prompt). decode: DECODE_OPTIONS (tbd_variants.py's decoding='mode',
    temperature and soft=(steps, width) among them), sampling from a generator of `seed`."""
    name = "tbd_vla"

    def __init__(self, model, grounding=None, H_a=None, latency=0, rtc="rtc", freeze="executed",
                 seed=0, image_fit="pad", **decode):
        super().__init__()
        unknown = sorted(set(decode) - set(DECODE_OPTIONS))
        check(not unknown, f"unknown policy options {unknown}; decoding: {DECODE_OPTIONS}")
        want = (grounding.tokenizer.spans if grounding is not None
                else [n for n, _ in prompt_layout(model.cfg)])
        given = "grounding part" if grounding else "paper prompt"
        check(list(model.spans) == list(want), f"the model's prompt has the spans "
              f"{list(model.spans)}, its {given} {list(want)}: give TBDPolicy the grounding "
              "part the model was built with (tbd_checkpoint.load_checkpoint returns it)")
        self.model = model
        self.grounding = grounding
        self.H_a = H_a or model.cfg.H_a
        self.options = {"H_a": self.H_a, "latency": latency, "rtc": rtc, "freeze": freeze,
                        "seed": seed, "image_fit": image_fit, **decode}
        self.latency = latency
        self.rtc = rtc
        self.freeze = freeze
        self.image_fit = image_fit
        self.spaces = {}              # set_stats: the ranges of each space the values may arrive in
        self.declared = None          # set_stats: the space they are said to arrive in
        self.decode_options = {k: v for k, v in decode.items() if v is not None}
        for name, v, ok in (("rtc", rtc, ("none", "naive", "rtc")), ("image_fit", image_fit,
                            IMAGE_FITS), ("freeze", freeze, ("executed", "tokens"))):
            if v not in ok:
                raise ValueError(f"{name}={v!r} is not one of {ok}")
        if not 0 <= latency <= self.H_a or (rtc != "none" and self.H_a + latency > model.cfg.H_p):
            raise ValueError(f"need 0 <= latency <= H_a and H_a + latency <= H_p; got H_a="
                             f"{self.H_a}, latency={latency}, H_p={model.cfg.H_p}")
        self.generator = torch.Generator(device=model.action_lo.device).manual_seed(seed)
        self.warned = set()
        self.reset()

    def reset(self):
        self.queue = []
        self._last = None              # the decoder's output for the newest chunk, and its start

    def last_chunk(self):
        """The newest chunk since reset() (a new one is a new dict), or None: the decoder's output
        (actions [N, start + H_a, D_a], tokens, trace, passes), 'start' its first queued index."""
        return self._last

    def set_stats(self, stats, normalized_by=None):
        """MinMax ranges from LeRobot's dataset_stats; normalized_by: what its normalizer did.
        The other spaces' ranges are kept, to refuse a batch that fits one better (check_space)."""
        self.model.set_stats(*lerobot_ranges(stats, normalized_by))
        z = all({"mean", "std"} <= set(stats[k]) for k in ("observation.state", "action"))
        self.spaces = {m: lerobot_ranges(stats, m) for m in NORMALIZED_BY if z or m != "MEAN_STD"}
        self.declared = normalized_by

    def check_stats(self):
        if not bool(self.model.stats_set):
            raise ValueError("normalization statistics never set (values read as in [-1, 1]): call "
                             "policy.set_stats(dataset.meta.stats) for raw values, normalized_by="
                             "'MEAN_STD' or 'MIN_MAX' behind LeRobot's normalizer")

    def check_space(self, name, x, which):
        """Refused: a training batch over 5% outside a dataset's stats (set_stats; 50% for ranges
        from a sample, model.set_stats), stats of another space; one of >= 8 rows spanning under
        3/4 of the declared range and a quarter more of another space's, none of it outside (the
        wrong normalized_by: a few of the bins used). A sliver warns."""
        m = self.model
        x = x.reshape(-1, x.shape[-1]).float()                  # [..., D] -> [M, D]
        outside, span = fit_of(x, *((m.state_lo, m.state_hi), (m.action_lo, m.action_hi))[which])
        msg = (f"{outside:.0%} of the batch's {name} values lie outside the normalization range "
               f"and are clipped, and they span {span:.1%} of it: give set_stats the statistics "
               "of the values as they arrive (normalized_by= behind LeRobot's normalizer)")
        if outside > (0.05 if self.spaces else 0.5):
            raise ValueError(msg)
        for mode, ranges in self.spaces.items():
            o, s = fit_of(x, ranges[2 * which], ranges[2 * which + 1])
            if len(x) >= 8 and mode != self.declared and o <= 0.01 and 1.25 * span < min(s, 0.95):
                raise ValueError(f"the batch's {name} values span {span:.1%} of the range "
                                 f"normalized_by={self.declared!r} gives and {s:.1%} of the "
                                 f"one of normalized_by={mode!r}: call set_stats(stats, "
                                 f"normalized_by={mode!r}) if that is how they arrive")
        if span < 0.05 and len(x) >= 8 and name not in self.warned:
            self.warned.add(name)
            warnings.warn(msg)

    def batch_action(self, batch):
        """The batch's action chunk and action_is_pad, or an error that names the fix."""
        H_p = self.model.cfg.H_p
        fix = (f"make the LeRobotDataset with delta_timestamps={{'action': [i / fps for i in "
               f"range({H_p})]}}, which builds the chunk [N, H_p={H_p}, D_a]")
        action = batch.get("action")
        if action is None:
            raise ValueError(f"the batch has no 'action' to train on: {fix}; keys: {sorted(batch)}")
        if not torch.is_tensor(action) or action.ndim != 3:
            raise ValueError(f"action is {list(getattr(action, 'shape', []))}, not a chunk: {fix}")
        return action, batch.get("action_is_pad")

    def forward(self, batch, reduction="mean"):
        """The loss of a LeRobot batch (a scalar, or [N] for reduction='none'), and its parts."""
        self.check_stats()
        m = self.model
        action, is_pad = self.batch_action(batch)
        state = batch.get("observation.state")
        if torch.is_tensor(state) and state.ndim == 2 and state.shape[1] == m.cfg.D_s:
            self.check_space("observation.state", state, 0)
        real = action if is_pad is None or is_pad.shape != action.shape[:2] else action[~is_pad]
        if real.shape[-1] == m.cfg.D_a:
            self.check_space("action", real, 1)
        out = model_loss(m, batch, reduction, fit=self.image_fit, grounding=self.grounding)
        return out["loss"], {k: v.detach().tolist() for k, v in out.items()}

    def get_optim_params(self, weight_decay=0.01):
        """AdamW's groups (paper: weight decay 0.01), decay on the matrices only; train.py uses
        torch.optim.AdamW(groups, lr, betas=(0.9, 0.95))."""
        decay = [p for p in self.parameters() if p.dim() >= 2]
        rest = [p for p in self.parameters() if p.dim() < 2]
        return [{"params": decay, "weight_decay": weight_decay},
                {"params": rest, "weight_decay": 0.0}]

    def decode(self, batch, horizon, frozen=None):
        """The decoder's output for a chunk of `horizon` timesteps (the grounding part's pass first,
        if any), with this policy's decoding options: the one place that decodes."""
        inputs = model_inputs(self.model, batch, self.image_fit)
        d = dict(self.decode_options)
        plain = {k: d.pop(k) for k in ("n_d", "use_cache", "goal") if k in d}
        options = {**plain, **decoder_options(self.model, frozen, self.generator, **d)}
        check(self.grounding is not None or "goal" not in options,
              "goal= (an oracle's answer) needs the grounding part")
        if self.grounding is None:
            return self.model.decode_chunk(*inputs, horizon=horizon, **options)
        return self.grounding.decode_chunk(self.model, *inputs, horizon=horizon, **options)

    @torch.no_grad()
    def predict_action_chunk(self, batch, horizon=None, **kwargs):
        """The next `horizon` (default H_p) actions [N, horizon, D_a]; the queue is left alone.
        LeRobot's RTC keywords: inference_delay d with prev_chunk_left_over [N, >= d, D_a]
        (actions as this policy gives them) freeze its first d actions (hard in-painting)."""
        self.check_stats()
        frozen = self.lerobot_frozen(**kwargs)
        horizon = horizon or self.model.cfg.H_p
        return self.decode(batch, horizon, frozen)["actions"][:, :horizon]

    def lerobot_frozen(self, noise=None, inference_delay=None, prev_chunk_left_over=None,
                       execution_horizon=None, **unknown):
        """The frozen bins [N, d * D_a] that LeRobot's RTC keywords ask for, or None; a keyword
        this decoder cannot honour is an error that names it."""
        cannot = sorted(unknown) + [k for k, v in (("noise", noise), ("execution_horizon",
                                                   execution_horizon)) if v is not None]
        if cannot:
            raise ValueError(f"TBD-VLA cannot honour {cannot}: it takes inference_delay and "
                             "prev_chunk_left_over (hard in-painting); noise and execution_horizon "
                             "belong to continuous-noise decoders (pass None)")
        if not inference_delay:
            return None
        left = prev_chunk_left_over
        if not torch.is_tensor(left) or left.ndim != 3 or left.shape[1] < inference_delay:
            raise ValueError(f"inference_delay={inference_delay} needs prev_chunk_left_over [N, "
                             f">= {inference_delay}, D_a], got {list(getattr(left, 'shape', []))}")
        return self.action_bins(left[:, :inference_delay])

    @torch.no_grad()
    def select_action(self, batch, **kwargs):
        """One action [N, D_a] for a batched observation, or [D_a] for one (state [D_s]).
        LeRobot's keywords are refused unless None: the queue runs its own RTC (latency=)."""
        given = sorted(k for k, v in kwargs.items() if v is not None)
        if given:
            raise ValueError(f"select_action cannot honour {given}: its queue runs real-time "
                             "chunking itself (TBDPolicy(latency=...)); predict_action_chunk "
                             "takes inference_delay and prev_chunk_left_over")
        self.check_stats()
        single = batch["observation.state"].ndim == 1
        if single:                                                  # add the batch dimension
            batch = {k: [v] if k == "task" and isinstance(v, str) else
                     v[None] if k.startswith("observation.") else v for k, v in batch.items()}
        if self._last is None:
            self.plan(batch)                          # the first chunk: synchronous
        if len(self.queue) <= self.latency:
            self.plan(batch)                          # the queue's last `latency` run meanwhile
        action = self.queue.pop(0)
        return action[0] if single else action

    def plan(self, batch):
        """Decode the next chunk, only the blocks it executes, and queue its H_a actions."""
        start = 0 if self._last is None or self.rtc == "none" else self.latency
        frozen = self.frozen_prefix() if start and self.rtc == "rtc" else None
        out = self.decode(batch, start + self.H_a, frozen)
        self._last = {**out, "start": start}
        self.queue += list(out["actions"][:, start:start + self.H_a].unbind(1))

    def frozen_prefix(self):
        """Bins [N, latency * D_a] of the queued actions that run while the chunk is computed."""
        if self.freeze == "tokens":
            D_a = self.model.cfg.D_a
            end = self._last["start"] + self.H_a
            return self._last["tokens"][:, (end - self.latency) * D_a:end * D_a]
        return self.action_bins(torch.stack(self.queue, 1))          # [N, latency, D_a] queued

    def action_bins(self, actions):
        """Bins [N, T * D_a] of actions [N, T, D_a] as this policy gives them (hard in-painting)."""
        u = normalize(actions.float(), self.model.action_lo, self.model.action_hi)
        return to_bins(u, self.model.cfg.N_b).flatten(1)

    def save_pretrained(self, directory):
        """directory/config.json and model.pt (tbd_checkpoint.save_pretrained)."""
        import tbd_checkpoint
        tbd_checkpoint.save_pretrained(self, directory)

    @classmethod
    def from_pretrained(cls, directory, device="cpu"):
        """The policy save_pretrained wrote, any of its formats (tbd_checkpoint.load_pretrained)."""
        import tbd_checkpoint
        return tbd_checkpoint.load_pretrained(directory, device)
