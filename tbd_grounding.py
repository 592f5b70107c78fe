"""The grounding part: not in the paper, on in both toy worlds (data/reach2d.py's MODEL_OPTIONS).

Why it exists: a VLA's backbone comes pre-trained to say where things are in an image, and
the actions read that knowledge. This toy's small network has no such prior, and without one
it rarely reaches the named target (12% of Reach2D episodes, one seed: docs/results.md). So the
prompt asks questions and the model answers them before it writes any action:

    [visual] <colour>-x? <colour>-y? ... State: ... , Task: ... target-x? target-y? <answer> ,
    Actions: ...

"where is the <colour> target?" is answered from the image alone, "where is the named target
(the agent, the obstacle)?" from the image and the instruction. Their answers, and the offsets
(target - agent) / 2 and (obstacle - agent) / 2, are written into the prompt as bins, so the
actions read an answer instead of re-deriving it. Training teaches the answers from labels
('ground.*', data/episodes.py) and feeds the true answer to the actions (teacher forcing).

tbd_vla.TBDVLA reaches this part through three named steps, which do nothing there:
    ground_prompt   the true answer in the training prompt          (embed_prefix)
    ground_loss     the answers' cross-entropy beside the action loss (loss)
    ground_decode   one causal pass answers the queries at inference  (decode_chunk)
This file's TBDConfig and TBDVLA are tbd_vla.py's with these fields and steps.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

import tbd_vla
from tbd_vla import soft_bin_targets, to_bins


@dataclass
class TBDConfig(tbd_vla.TBDConfig):
    """tbd_vla.TBDConfig and the grounding part's fields [toy], all off: the paper's prompt."""
    ground_colours: tuple = ()    # "where is the <colour> target?"
    goal_query: bool = False      # "where is the named target?"
    goal_offset: bool = False     # the prompt also states (answer - agent) / 2
    agent_query: bool = False     # "where is the agent?": the offset's agent
    obstacle_query: bool = False  # "where is the obstacle?" (and its offset)
    ground_weight: float = 1.0    # the grounding loss's weight beside the action loss

    def rules(self):
        return super().rules() + [
            (self.goal_query or not self.goal_offset, "goal_offset=True needs goal_query=True"),
            (self.goal_query or not self.obstacle_query, "obstacle_query needs goal_query=True"),
            (self.goal_offset or not self.agent_query, "agent_query=True needs goal_offset=True"),
            (not self.goal_offset or self.D_s >= 2 or self.agent_query,
             f"goal_offset needs state[:, :2] to be the agent's position, but D_s={self.D_s}"),
            (0 <= self.ground_weight < math.inf,
             f"ground_weight={self.ground_weight} must be finite, >= 0"),
        ]


def query_counts(cfg):
    """(n_q, n_ans): the goal queries' tokens (x, y per query: the target, then the agent and
    the obstacle if asked) and the answer's (theirs, then the offsets from the agent)."""
    asked = [cfg.goal_query, cfg.goal_query and cfg.agent_query,
             cfg.goal_query and cfg.obstacle_query]
    offsets = [cfg.goal_offset, cfg.goal_offset and cfg.obstacle_query]
    return 2 * sum(asked), 2 * sum(asked) + 2 * sum(offsets)


def prompt_layout(cfg):
    """tbd_vla.prompt_layout with the colour queries after the visual tokens, and the goal
    queries and their answer after the instruction (empty spans when off)."""
    n_q, n_ans = query_counts(cfg)
    spans = []
    for name, n in tbd_vla.prompt_layout(cfg):
        spans.append((name, n))
        if name == "visual":
            spans.append(("colour_queries", 2 * len(cfg.ground_colours)))
        if name == "task":
            spans += [("goal_queries", n_q), ("answer", n_ans)]
    return spans


class Tokenizer(tbd_vla.Tokenizer):
    """tbd_vla.Tokenizer and, after its tokens, one per query: x, y per colour, then x, y per
    goal query. The answer is MASK until known."""
    layout = staticmethod(prompt_layout)

    def __init__(self, cfg):
        super().__init__(cfg)
        self.where0 = self.PH + 1  # x, y queries per colour
        self.goal0 = self.where0 + 2 * len(cfg.ground_colours)  # x, y per goal query
        queries = self.spans["goal_queries"]
        self.vocab_size = self.goal0 + queries.stop - queries.start
        answer = self.spans["answer"]
        self.unknown_answer = [self.MASK] * (answer.stop - answer.start)

    def parts(self, state_bins, text):
        return {**super().parts(state_bins, text),
                "colour_queries": list(range(self.where0, self.goal0)),
                "goal_queries": list(range(self.goal0, self.vocab_size)),
                "answer": self.unknown_answer}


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
    pairs = []  # (logits, target)
    if c.ground_colours and "ground.xy" in labels:
        tokens = F.pad(model.bin_tokens, (0, 1), value=model.tok.ABSENT)
        g = model.bin_logits(h[:, :G], tokens)  # [N, G, N_b + 1]
        xy = soft_bin_targets(labels["ground.xy"].flatten(1), c.N_b, c.target_sigma)
        present = labels["ground.present"].bool().repeat_interleave(2, 1)[..., None]  # [N, G, 1]
        absent = F.one_hot(torch.tensor(c.N_b, device=g.device), c.N_b + 1).float()
        pairs.append((g, torch.where(present, F.pad(xy, (0, 1)), absent)))
    if c.goal_query:
        g = model.bin_logits(h[:, G:])  # [N, n_q, N_b]
        pairs.append((g, soft_bin_targets(goal.to(g.device).float(), c.N_b, c.target_sigma)))
    if not pairs:
        return None
    if reduction == "none":  # each sample's mean over its queries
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
        goal_bins = model.bin_logits(h).argmax(-1)  # [N, n_q]
        passes = 1
    else:
        goal_bins = to_bins(goal.to(prefix.device).float().clamp(-1, 1), model.cfg.N_b)
    answer = answer_bins(model, model.centres[goal_bins], state)
    rest = prefix[:, model.spans["answer"].stop:]
    prefix = torch.cat([prefix[:, :A], model.embed(model.tok.bin_token(answer)), rest], 1)
    return prefix, model.centres[goal_bins], passes


class TBDVLA(tbd_vla.TBDVLA):
    """tbd_vla.TBDVLA with the grounding part's three steps. decode_chunk(goal=[N, n_q]) gives
    the answer instead (an oracle)."""
    config_class = TBDConfig
    tokenizer = Tokenizer
    decode_keys = tbd_vla.TBDVLA.decode_keys + ("goal",)
    prompt_spans = ("colour_queries", "goal_queries")


    def ground_prompt(self, ids, state, labels):
        """The true answer (labels' 'ground.*') in the answer span; without labels MASK stays."""
        goal = goal_label(self, labels) if labels and self.cfg.goal_query else None
        if goal is None:
            return ids
        V = self.spans["visual"].stop
        answer = self.spans["answer"]
        answer_ids = self.tok.bin_token(answer_bins(self, goal, state))  # [N, n_ans]
        ids[:, answer.start - V:answer.stop - V] = answer_ids
        return ids

    def ground_loss(self, out, h, labels, reduction):
        loss = grounding_loss(self, h, labels, goal_label(self, labels), reduction)
        if loss is None:  # no label the model asks for
            return out
        return {**out, "ground_loss": loss, "loss": out["loss"] + self.cfg.ground_weight * loss}

    def ground_decode(self, prefix, state, options, cache):
        return ground(self, prefix, state, options.get("goal"), cache)
