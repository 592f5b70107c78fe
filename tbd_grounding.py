"""The grounding part: not in the paper, on in both toy worlds (data/reach2d.py's MODEL_OPTIONS).

Why it exists: a VLA's backbone comes pre-trained to say where things are in an image, and
the actions read that knowledge. This toy's small network has no such prior, and without one
it rarely reaches the named target (docs/results.md). So the prompt asks questions and the
model answers them before it writes any action:

    [visual] <colour>-x? <colour>-y? ... State: ... , Task: ... target-x? target-y? <answer> ,
    Actions: ...

"where is the <colour> target?" is answered from the image alone, "where is the named target
(the agent, the obstacle)?" from the image and the instruction. Their answers, and the offsets
(target - agent) / 2 and (obstacle - agent) / 2, are written into the prompt as bins, so the
actions read an answer instead of re-deriving it. Training teaches the answers from labels
('ground.*', data/episodes.py) and feeds the true answer to the actions (teacher forcing).

It composes a tbd_vla.TBDVLA from outside, through the model's own arguments:

    g = Grounding(GroundingConfig(goal_query=True, ...), cfg)
    model = TBDVLA(cfg, tokenizer=g.tokenizer)     # the prompt with the queries' spans
    g.loss(model, images, state, tasks, action, labels=labels)     # the answers' loss beside
    g.decode_chunk(model, images, state, tasks)    # one causal pass answers, then the chunk
"""
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from tbd_vla import (TBDVLA, Config, KVCache, TBDConfig, Tokenizer, check, prompt_layout, soft_bin_targets,
                     to_bins)


@dataclass
class GroundingConfig(Config):
    """The grounding part's fields [toy]; all off is the paper's prompt (no Grounding at all)."""
    ground_colours: tuple = ()    # "where is the <colour> target?"
    goal_query: bool = False      # "where is the named target?"
    goal_offset: bool = False     # the prompt also states (answer - agent) / 2
    agent_query: bool = False     # "where is the agent?": the offset's agent
    obstacle_query: bool = False  # "where is the obstacle?" (and its offset)
    ground_weight: float = 1.0    # the grounding loss's weight beside the action loss

    def rules(self):
        return [
            (self.goal_query or not self.goal_offset, "goal_offset=True needs goal_query=True"),
            (self.goal_query or not self.obstacle_query, "obstacle_query needs goal_query=True"),
            (self.goal_offset or not self.agent_query, "agent_query=True needs goal_offset=True"),
            (0 <= self.ground_weight < math.inf,
             f"ground_weight={self.ground_weight} must be finite, >= 0"),
        ]

    def on(self):
        """Whether it asks anything (else the model is the paper's, with no Grounding)."""
        return bool(self.ground_colours) or self.goal_query


def query_counts(g):
    """(n_q, n_ans): the goal queries' tokens (x, y per query: the target, then the agent and
    the obstacle if asked) and the answer's (theirs, then the offsets from the agent)."""
    asked = [g.goal_query, g.goal_query and g.agent_query, g.goal_query and g.obstacle_query]
    offsets = [g.goal_offset, g.goal_offset and g.obstacle_query]
    return 2 * sum(asked), 2 * sum(asked) + 2 * sum(offsets)


def grounded_layout(cfg, g):
    """tbd_vla.prompt_layout with the colour queries after the visual tokens, and the goal
    queries and their answer after the instruction (empty spans when off)."""
    n_q, n_ans = query_counts(g)
    spans = []
    for name, n in prompt_layout(cfg):
        spans.append((name, n))
        if name == "visual":
            spans.append(("colour_queries", 2 * len(g.ground_colours)))
        if name == "task":
            spans += [("goal_queries", n_q), ("answer", n_ans)]
    return spans


def answer_bins(model, g, goal, state):
    """Bins [N, n_ans] of the answer to the goal queries, goal [N, n_q] (the target's x y, then
    the agent's, the obstacle's), quantized as at inference; then (goal_offset) (target - agent)
    / 2 and (obstacle - agent) / 2, the agent being its answer (agent_query) or state[:2]."""
    N_b = model.cfg.N_b
    goal = model.centres[to_bins(goal.to(state.device).float().clamp(-1, 1), N_b)]
    agent = goal[:, 2:4] if g.agent_query else state[:, :2].float()
    offsets = [goal[:, :2]] + ([goal[:, -2:]] if g.obstacle_query else [])
    parts = [goal] + ([(xy - agent) / 2 for xy in offsets] if g.goal_offset else [])
    return to_bins(torch.cat(parts, 1).clamp(-1, 1), N_b)


def goal_label(g, labels):
    """The goal queries' label [N, n_q]: labels['ground.goal'] (then .agent, .obstacle), or None."""
    keys = [k for k, on in (("ground.goal", g.goal_query), ("ground.agent", g.agent_query),
                            ("ground.obstacle", g.obstacle_query)) if on]
    for key in keys:
        check(key in labels, f"goal_query / agent_query / obstacle_query need the grounding label "
              f"{key!r} (where the named target / the agent / the obstacle is); without it train "
              "with goal_query=False")
    return torch.cat([labels[k] for k in keys], 1) if keys else None


def grounding_loss(model, g, h, labels, goal, reduction="mean"):
    """Cross-entropy of the queries' answers from their hidden states h [N, G + n_q, d] (colour
    queries, then goal queries) against soft targets; a colour not in the scene is ABSENT. None
    when the labels hold nothing the model asks for."""
    N_b, sigma = model.cfg.N_b, model.cfg.target_sigma
    G = 2 * len(g.ground_colours)
    pairs = []  # (logits, target)
    if g.ground_colours and "ground.xy" in labels:
        tokens = F.pad(model.bin_tokens, (0, 1), value=model.tok.ABSENT)
        logits = model.bin_logits(h[:, :G], tokens)  # [N, G, N_b + 1]
        xy = soft_bin_targets(labels["ground.xy"].flatten(1), N_b, sigma)
        present = labels["ground.present"].bool().repeat_interleave(2, 1)[..., None]  # [N, G, 1]
        absent = F.one_hot(torch.tensor(N_b, device=logits.device), N_b + 1).float()
        pairs.append((logits, torch.where(present, F.pad(xy, (0, 1)), absent)))
    if g.goal_query:
        logits = model.bin_logits(h[:, G:])  # [N, n_q, N_b]
        pairs.append((logits, soft_bin_targets(goal.to(logits.device).float(), N_b, sigma)))
    if not pairs:
        return None
    if reduction == "none":  # each sample's mean over its queries
        return sum(F.cross_entropy(x.transpose(1, 2), t.transpose(1, 2), reduction="none").mean(1)
                   for x, t in pairs)
    return sum(F.cross_entropy(x.flatten(0, 1), t.flatten(0, 1)) for x, t in pairs)


class Grounding:
    """The grounding part beside a TBDVLA: its prompt (tokenizer), its loss and its answer pass.
    cfg: a GroundingConfig; model_cfg: the TBDConfig of the model it serves."""
    READ = ("colour_queries", "goal_queries")   # the prompt spans its loss reads

    def __init__(self, cfg, model_cfg):
        check(not cfg.goal_offset or model_cfg.D_s >= 2 or cfg.agent_query,
              f"goal_offset needs state[:, :2] to be the agent's position, but D_s={model_cfg.D_s}")
        self.cfg = cfg
        layout = grounded_layout(model_cfg, cfg)
        self.tokenizer = Tokenizer(model_cfg, layout, blank=("answer",))

    def prompt_ids(self, model, state, tasks, labels):
        """The prompt's ids [N, P - V], the true answer (labels' 'ground.*') in the answer span;
        without the labels MASK stays there."""
        ids = model.prompt_ids(state, tasks)
        goal = goal_label(self.cfg, labels) if labels and self.cfg.goal_query else None
        if goal is None:
            return ids
        V = model.spans["visual"].stop
        answer = model.spans["answer"]
        ids[:, answer.start - V:answer.stop - V] = model.tok.bin_token(
            answer_bins(model, self.cfg, goal, state))  # [N, n_ans]
        return ids

    def loss(self, model, images, state, tasks, action, is_pad=None, labels=None, generator=None,
             reduction="mean", mask=None):
        """TBDVLA.loss with the answer teacher-forced, and the answers' cross-entropy beside it,
        weighted by ground_weight (labels: 'ground.*')."""
        labels = labels or {}
        ids = self.prompt_ids(model, state, tasks, labels)
        out = model.loss(images, state, tasks, action, is_pad, generator, reduction, ids=ids,
                         read=self.READ, mask=mask)
        h = out.pop("hidden")
        loss = grounding_loss(model, self.cfg, h, labels, goal_label(self.cfg, labels), reduction)
        if loss is None:  # no label the model asks for
            return out
        return {**out, "ground_loss": loss, "loss": out["loss"] + self.cfg.ground_weight * loss}

    def answer(self, model, prefix, state, goal=None, cache=None):
        """At inference (goal_query): one causal pass over the prefix up to the answer (written to
        the cache) answers the goal queries with argmax bins, or `goal` [N, n_q] does (an oracle);
        the answer goes into the prompt. -> (prefix [N, P, d], answer in [-1, 1] or None, passes)."""
        if not self.cfg.goal_query:
            return prefix, None, 0
        A = model.spans["answer"].start
        passes = 0
        if goal is None:
            queries = model.spans["goal_queries"]
            h = model.forward(prefix[:, :A], list(range(A)), cache, A, out=queries)
            goal_bins = model.bin_logits(h).argmax(-1)  # [N, n_q]
            passes = 1
        else:
            goal_bins = to_bins(goal.to(prefix.device).float().clamp(-1, 1), model.cfg.N_b)
        answer = answer_bins(model, self.cfg, model.centres[goal_bins], state)
        rest = prefix[:, model.spans["answer"].stop:]
        prefix = torch.cat([prefix[:, :A], model.embed(model.tok.bin_token(answer)), rest], 1)
        return prefix, model.centres[goal_bins], passes

    @torch.no_grad()
    def decode_chunk(self, model, images, state, tasks, goal=None, use_cache=True, **options):
        """TBDVLA.decode_chunk after the answer pass (goal [N, n_q]: the oracle's answer instead),
        the pass's keys and values already in the cache; the output also holds 'goal' (the answer
        in [-1, 1], or None) and 'grounding_passes'."""
        prefix = model.embed_prefix(images, state, tasks)
        cache = KVCache(len(model.blocks)) if use_cache else None
        prefix, answer, passes = self.answer(model, prefix, state, goal, cache)
        out = model.decode_chunk(images, state, tasks, use_cache=use_cache, prefix=prefix,
                                 cache=cache, **options)
        return {**out, "goal": answer, "grounding_passes": passes}


def grounding_options(has_goal, has_agent, D_s):
    """The GroundingConfig flags for recorded data with or without these labels."""
    agent = has_goal and has_agent
    return {"goal_query": has_goal, "agent_query": agent,
            "goal_offset": has_goal and (agent or D_s >= 2)}


def repoint(batch, colours, rng, frac):
    """Re-point a share `frac` of a batch's instructions, in place, at another target in the scene
    (its colour word, its ground.goal from ground.xy [N, C, 2]), every action padded: a recorded
    scene has one instruction, so a run can learn its goal from the image. rng: numpy's."""
    for i in [i for i, r in enumerate(rng.random(len(batch["task"]))) if r < frac]:
        words = batch["task"][i].split()
        named = [j for j, w in enumerate(words) if w in colours]
        others = [c for c, on in zip(colours, batch["ground.present"][i]) if on and c not in words]
        if len(named) != 1 or not others:
            continue                                  # no single colour word, or no other target
        new = others[int(rng.integers(len(others)))]
        words[named[0]] = new
        batch["task"][i] = " ".join(words)
        batch["ground.goal"][i] = batch["ground.xy"][i, colours.index(new)]
        batch["action_is_pad"][i] = True


def split_options(options):
    """(TBDConfig, GroundingConfig) of one dict of both classes' fields (a world's MODEL_OPTIONS, a
    command line's); an unknown key is refused by TBDConfig, naming the valid ones."""
    g_keys = set(GroundingConfig.__dataclass_fields__)
    cfg = TBDConfig.from_dict({k: v for k, v in options.items() if k not in g_keys})
    return cfg, GroundingConfig.from_dict({k: v for k, v in options.items() if k in g_keys})


def compose(cfg, g):
    """(TBDVLA, Grounding or None) of a TBDConfig and a GroundingConfig: the grounding part when
    it asks anything, its prompt the model's; the one place the two are put together."""
    if not g.on():
        return TBDVLA(cfg), None
    grounding = Grounding(g, cfg)
    return TBDVLA(cfg, tokenizer=grounding.tokenizer), grounding


def build_model(options):
    """compose() of split_options(options)."""
    return compose(*split_options(options))
