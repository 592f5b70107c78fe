"""Robustness perturbations: level 0 is the identity, shapes and dtypes are kept, severity is monotone."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from data import reach2d as R
from data.perturb import TYPES, Perturbation, perturb_task, push_start


def obs(seed, kind=None, level=0, steps=0):
    env = R.Reach2D(perturb=None if kind is None else Perturbation(kind, level))
    o = env.reset(seed)
    for _ in range(steps):
        o = env.step(env.expert())[0]
    return o, env


@settings(max_examples=20)
@given(st.sampled_from(TYPES), st.integers(0, 300))
def test_level_zero_is_the_identity(kind, seed):
    a, ea = obs(seed, steps=2)
    b, eb = obs(seed, kind, 0, steps=2)
    assert np.array_equal(a["observation.image"], b["observation.image"]) and a["task"] == b["task"]
    assert np.array_equal(a["observation.state"], b["observation.state"]) and np.array_equal(ea.goal, eb.goal)


@settings(max_examples=20)
@given(st.sampled_from(TYPES), st.integers(1, 5), st.integers(0, 300))
def test_every_level_keeps_the_observation_format(kind, level, seed):
    o, _ = obs(seed, kind, level, steps=1)
    assert o["observation.image"].dtype == np.uint8 and o["observation.image"].shape == (R.IMG, R.IMG, 3)
    assert o["observation.state"].dtype == np.float32 and o["observation.state"].shape == (4,)
    assert isinstance(o["task"], str) and o["task"].strip()


@pytest.mark.parametrize("kind", ["camera", "light", "background", "sensor"])
def test_image_perturbations_grow_with_the_level(kind):
    def change(level):
        return np.mean([np.abs(obs(s, kind, level)[0]["observation.image"].astype(float)
                               - obs(s)[0]["observation.image"]).mean() for s in range(8)])
    d = [change(lv) for lv in range(6)]
    assert d[0] == 0 and all(a < b for a, b in zip(d, d[1:])), np.round(d, 2)


def test_robot_init_moves_the_start_out_of_the_demo_region():
    starts = np.stack([R.sample_scene(s)["start"] for s in range(200)])
    spread = [np.abs(push_start(starts, lv)).max(1).mean() for lv in range(6)]
    assert all(a < b for a, b in zip(spread, spread[1:]))
    assert (np.abs(push_start(starts, 5)) > 0.9).any() and (np.abs(starts) <= 0.9).all()


def test_language_levels_are_unseen_and_keep_or_hide_the_colour():
    task, colour = "reach the red target", "red"
    outs = [perturb_task(task, colour, lv, 3) for lv in range(6)]
    assert outs[0] == task and len(set(outs)) == 6
    seen = {p.format(c) for p in R.PHRASES for c in R.COLOUR_NAMES}
    assert not seen & set(outs[1:])
    assert "red" in outs[1] and "ruby" in outs[2] and "red" not in outs[3]


def test_every_perturbed_instruction_fits_the_models_context():
    from tbd_vla import TBDConfig, Tokenizer
    tok = Tokenizer(TBDConfig(words=R.VOCAB))
    for seed in range(30):
        for level in range(6):
            for phrase in R.PHRASES:
                for colour in R.COLOUR_NAMES:
                    text = perturb_task(phrase.format(colour), colour, level, seed)
                    assert len(tok.encode_text(text)) <= tok.cfg.max_text, text


def test_layout_adds_a_distractor_and_the_expert_still_succeeds():
    for seed in range(20):
        _, env = obs(seed, "layout", 5)
        assert len(env.scene["targets"]) == 4
        info = {}
        for _ in range(R.MAX_STEPS):
            _, _, term, trunc, info = env.step(env.expert())
            if term or trunc:
                break
        assert info["is_success"], seed


def test_unknown_perturbations_are_refused():
    with pytest.raises(ValueError, match="unknown perturbation 'fog'"):
        Perturbation("fog", 1)
    with pytest.raises(ValueError, match="level must be 0..5"):
        Perturbation("light", 6)
