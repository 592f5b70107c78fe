"""Grounding, the stand-in for VLM pre-training: the goal queries answer "where is the named target?" in
the prompt, and the actions read the answer (a short chain of thought before acting)."""
import zlib

import numpy as np
import pytest
import torch

from conftest import batch_loss, decode, grounding_of, make_model, make_obs
from tbd_grounding import GroundingConfig, answer_bins
from tbd_vla import TBDConfig, TBDVLA
from tbd_vla import bin_embedding_init
from test_no_leakage import layout_logits, setup


@torch.no_grad()
def test_the_goal_queries_never_see_their_answers_but_the_actions_do(model, obs):
    x0, xt = setup(model, obs)
    goal_a, goal_b = torch.zeros(3, 2), torch.full((3, 2), 0.7)
    acts_a, pre_a = layout_logits(model, obs, x0, xt, goal=goal_a)
    acts_b, pre_b = layout_logits(model, obs, x0, xt, goal=goal_b)
    A = model.spans["answer"].start
    assert torch.equal(pre_a[:, :A], pre_b[:, :A])               # queries (and all before) are blind to it
    for k in range(model.K):                                      # every action block reads it
        assert not torch.allclose(acts_a[:, k], acts_b[:, k], atol=1e-6), k


@torch.no_grad()
def test_the_decoder_acts_on_the_argmax_answer_of_one_grounding_pass(model, obs):
    out = decode(model, obs, horizon=8)
    assert out["grounding_passes"] == 1
    x0, xt = setup(model, obs)
    _, pre = layout_logits(model, obs, x0, xt)
    answer = pre[:, model.spans["goal_queries"]].argmax(-1)    # [N, 2] bins of the goal queries
    assert torch.equal(out["goal"], model.centres[answer])
    oracle = decode(model, obs, horizon=8, goal=out["goal"])
    assert oracle["grounding_passes"] == 0 and torch.equal(oracle["tokens"], out["tokens"])


@torch.no_grad()
def test_a_different_answer_changes_the_actions(model, obs):
    a = decode(model, obs, horizon=8, goal=torch.full((3, 2), -0.8))
    b = decode(model, obs, horizon=8, goal=torch.full((3, 2), 0.8))
    assert not torch.allclose(a["trace"][0]["logits"], b["trace"][0]["logits"], atol=1e-5)


def test_training_with_goal_queries_needs_the_grounding_label(model, obs):
    batch = {**obs, "action": torch.zeros(3, model.cfg.H_p, model.cfg.D_a)}
    with pytest.raises(ValueError, match="ground.goal"):
        batch_loss(model, batch)
    assert batch_loss(model, {**batch, "ground.goal": torch.zeros(3, 2)})["ground_loss"] > 0


def test_with_agent_query_the_offset_comes_from_the_agents_answer_not_the_state():
    model = make_model(agent_query=True)
    state = torch.tensor([[0.5, -0.5, 0.0, 0.0]])
    answer = torch.tensor([[0.3, 0.2, -0.4, 0.6]])                # target x y, then agent x y, as drawn
    g = grounding_of(model).cfg
    bins = answer_bins(model, g, answer, state)[0]
    c = model.centres
    assert bins.shape == (6,) and torch.equal(bins[:4], answer_bins(model, g, answer, state * 0)[0][:4])
    offset = c[bins[4:]]
    expected = (c[bins[:2]] - c[bins[2:4]]) / 2                    # (target - agent) / 2, both as decoded
    assert (offset - expected).abs().max() <= 1 / model.cfg.N_b + 1e-6
    moved = answer_bins(model, g, answer, torch.tensor([[-0.9, 0.9, 0.0, 0.0]]))[0]
    assert torch.equal(moved, bins)                               # the state plays no part in the answer


def test_agent_query_asks_four_values_and_needs_its_label(obs):
    model = make_model(agent_query=True)
    assert model.spans["goal_queries"].stop - model.spans["goal_queries"].start == 4
    assert decode(model, obs)["goal"].shape == (3, 4)
    batch = {**obs, "action": torch.zeros(3, model.cfg.H_p, model.cfg.D_a), "ground.goal": torch.zeros(3, 2)}
    with pytest.raises(ValueError, match="ground.agent"):
        batch_loss(model, batch)
    assert batch_loss(model, {**batch, "ground.agent": torch.zeros(3, 2)})["ground_loss"] > 0
    with pytest.raises(ValueError, match="agent_query=True needs goal_offset=True"):
        GroundingConfig(goal_query=True, agent_query=True)


def test_the_default_config_is_the_papers_prompt_and_trains_on_plain_lerobot_batches():
    """TBDConfig() has no grounding part: the prompt is `State: s , Task: text , Actions: PH..`, and a batch
    of observation.image, observation.state, task and action is all it needs."""
    torch.manual_seed(0)
    plain = TBDVLA(TBDConfig(d_model=32, n_layer=1, n_head=2, N_b=16,
                             words=("reach", "the", "red", "blue", "target")))
    c, tok = plain.cfg, plain.tok
    assert [k for k, s in plain.spans.items() if s.stop > s.start] == ["visual", "State:", "state",
                                                                       ", Task:", "task",
                                                                       ", Actions:", "placeholders"]
    ids = tok.prompt_ids(torch.tensor([[1, 2, 3, 4]]), ["go"])[0].tolist()
    # an unknown word: one hashed token
    go = zlib.crc32(b"go") % c.unknown_buckets
    assert ids == ([tok.word_id["State:"]] + [tok.bin0 + b for b in (1, 2, 3, 4)] + [tok.word_id[","],
                                                                                     tok.word_id["Task:"]]
                   + [go] + [tok.PAD] * (c.max_text - 1) + [tok.word_id[","], tok.word_id["Actions:"]]
                   + [tok.PH] * (c.H_p // c.m))
    obs = make_obs(c)
    out = batch_loss(plain, {**obs, "action": torch.zeros(3, c.H_p, c.D_a)})    # no grounding labels needed
    assert "ground_loss" not in out and torch.isfinite(out["loss"])
    assert "grounding_passes" not in decode(plain, obs)


def test_bin_embeddings_are_tied_to_the_output_head_and_start_ordered():
    model = TBDVLA(make_model().cfg)
    assert model.head.weight is model.embed.weight
    e = bin_embedding_init(64, 64)
    sim = torch.nn.functional.normalize(e, dim=1) @ torch.nn.functional.normalize(e, dim=1).T
    for i in (5, 32, 58):                       # similarity falls with the distance between bins
        assert sim[i, i] > sim[i, i + 1] > sim[i, i + 3] > sim[i, (i + 16) % 64]


@torch.no_grad()
def test_the_grounding_probe_counts_the_misses_the_decoder_makes():
    """sample.grounding_misses against a simple oracle: decode each re-pointed instruction and measure."""
    from data import reach2d as R
    from sample import grounding_misses, to_batch
    model = make_model(N_b=64, words=R.VOCAB, ground_colours=R.COLOUR_NAMES, agent_query=True, image_size=32)
    seeds = range(4)
    dist, named = [], []
    for seed in seeds:
        env = R.Reach2D()
        obs = env.reset(seed)
        for colour, xy in zip(env.scene["colours"], env.scene["targets"]):
            o = {**obs, "task": f"reach the {colour} target"}
            answer = decode(model, to_batch([o], "cpu"), horizon=4)["goal"][0, :2]
            dist.append(float((answer - torch.tensor(xy, dtype=torch.float32)).norm()))
            named.append(bool((xy == env.goal).all()))
    far = float(np.median(dist))                        # splits them (an untrained model): the test can fail
    off = [d > far for d in dist]
    got = grounding_misses(model, grounding_of(model), seeds, far=far)
    assert got["word"] == pytest.approx(sum(off) / len(off)) and 0 < got["word"] < 1
    assert got["goal"] == pytest.approx(sum(o for o, n in zip(off, named) if n) / sum(named))
    plain = make_model(goal_query=False, goal_offset=False)
    assert grounding_misses(plain, grounding_of(plain), seeds) is None


def test_a_policy_refuses_a_grounded_model_without_its_grounding_part_and_the_part_without_its_prompt():
    """Without its Grounding, a model built with the grounding prompt would decode with the answer span left
    MASK: a silent wrong answer. Kills: a TBDPolicy that takes the model alone, or a grounding part beside a
    model of the paper's prompt."""
    from policy import TBDPolicy
    model = make_model()
    with pytest.raises(ValueError, match="give TBDPolicy the grounding part"):
        TBDPolicy(model)
    plain = make_model(goal_query=False, goal_offset=False, ground_colours=())
    with pytest.raises(ValueError, match="give TBDPolicy the grounding part"):
        TBDPolicy(plain, grounding_of(model))
    assert TBDPolicy(model, grounding_of(model)).grounding is grounding_of(model)
    assert TBDPolicy(plain).grounding is None
