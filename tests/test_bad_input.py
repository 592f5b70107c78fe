"""Bad input gets a clear error that names the problem, never a silent wrong answer."""
import pytest
import torch

from conftest import batch_loss, decode, grounded, make_obs, prefix_of, tiny_config
from tbd_grounding import GroundingConfig
from tbd_vla import TBDConfig


def test_images_in_neither_convention_or_out_of_range_are_refused_by_name(model, obs):
    img = obs["observation.image"]                                      # uint8 [N, H, W, 3]
    chw = img.permute(0, 3, 1, 2).float() / 255                         # float [N, 3, H, W] in [0, 1]
    nan = chw.clone()
    nan[0, 0, 0, 0] = float("nan")
    for image, msg in ((img[0], "must be a tensor"), (img.float() / 255, "channels-first"),
                       (img[..., :1], "must be RGB"),
                       (chw * 255, r"must lie in \[0, 1\]"), (nan, "NaN or inf"),
                       (img.int(), "uint8 or floating point"),
                       (img.numpy(), "must be a tensor")):
        with pytest.raises(ValueError, match=msg):
            decode(model, {**obs, "observation.image": image})


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf_in_state_or_action(model, obs, bad):
    state = obs["observation.state"].clone()
    state[0, 1] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        decode(model, {**obs, "observation.state": state})
    action = torch.zeros(3, model.cfg.H_p, model.cfg.D_a)
    action[1, 2, 0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        batch_loss(model, {**obs, "action": action})


def test_wrong_state_or_action_shape(model, obs):
    with pytest.raises(ValueError, match="observation.state"):
        decode(model, {**obs, "observation.state": obs["observation.state"][:, :2]})
    with pytest.raises(ValueError, match="action must be"):
        batch_loss(model, {**obs, "action": torch.zeros(3, 8, 2)})


def test_an_empty_instruction_is_one_of_no_words_and_a_too_long_one_is_refused(model, obs):
    """lerobot-eval sends "" for an environment without a task: the prompt's task span is all PAD,
    as for a task whose words are all punctuation; a task that is not a string is refused."""
    empty = prefix_of(model, {**obs, "task": ["", "a", "b"]})
    marks = prefix_of(model, {**obs, "task": ["?!", "a", "b"]})
    task = model.spans["task"]
    pad = model.embed.weight[model.tok.PAD]
    torch.testing.assert_close(empty, marks)
    torch.testing.assert_close(empty[0, task], pad.expand(task.stop - task.start, -1))
    assert decode(model, {**obs, "task": ["", "", ""]})["actions"].shape[0] == 3
    with pytest.raises(ValueError, match="24 words, more than TBDConfig.max_text=12"):
        decode(model, {**obs, "task": ["reach the " + "very " * 20 + "red target"] * 3})
    with pytest.raises(ValueError, match="task must be a string"):
        decode(model, {**obs, "task": [None, "a", "b"]})


@pytest.mark.parametrize("kw, msg", [(dict(H_p=15), "not divisible by m"), (dict(H_a=17), "H_a=17"),
                                     (dict(n_d=9), "n_d=9"), (dict(decoding="median"), "decoding"),
                                     (dict(unknown_buckets=0), "unknown_buckets"),
                                     (dict(mask_rule="sometimes"), "mask_rule")])
def test_configs_that_do_not_fit_are_refused(kw, msg):
    with pytest.raises(ValueError, match=msg):
        tiny_config(**kw)


def test_a_config_value_of_the_wrong_type_is_named():
    with pytest.raises(ValueError, match="d_model must be int, got '64'"):
        TBDConfig.from_dict({"d_model": "64"})
    assert TBDConfig(p_full=1).p_full == 1.0 and isinstance(TBDConfig(p_full=1).p_full, float)


def test_latency_that_does_not_fit_the_chunk_is_refused(model):
    from policy import TBDPolicy
    with pytest.raises(ValueError, match=r"H_a \+ latency <= H_p"):
        TBDPolicy(*grounded(model), H_a=14, latency=4)


def test_unknown_config_keys_are_named():
    with pytest.raises(ValueError, match=r"unknown TBDConfig keys \['dmodel'\]"):
        TBDConfig.from_dict({"dmodel": 3})


def test_a_horizon_outside_the_chunk_is_refused(model, obs):
    with pytest.raises(ValueError, match="horizon"):
        decode(model, obs, horizon=17)


def test_the_computed_offset_needs_a_position_in_the_state():
    """With D_s = 1, goal - state[:, :2] would broadcast [N, 2] - [N, 1] and give 4 bins without a word:
    the config is refused when it is made, before any data is read."""
    from conftest import make_model
    with pytest.raises(ValueError, match="goal_offset needs state"):
        make_model(D_s=1)
    plain = make_model(D_s=1, goal_offset=False)                     # without the offset, D_s = 1 is fine
    obs = make_obs(plain.cfg)
    assert torch.isfinite(batch_loss(plain,
                                     {**obs, "action": torch.zeros(3, 16, 2),
                                      "ground.goal": torch.zeros(3, 2)})["loss"])


def test_an_offset_without_the_goal_query_it_is_computed_from_is_refused():
    with pytest.raises(ValueError, match="goal_offset=True needs goal_query=True"):
        GroundingConfig(goal_offset=True)


@pytest.mark.parametrize("kw, msg",
                         [(dict(horizon=0), "horizon=0"), (dict(n_d=0), "n_d=0"), (dict(n_d=-1), "n_d=-1"),
                                     (dict(decoding="expectaton"), "expectaton")])
def test_decoder_settings_that_would_silently_change_meaning_are_refused(model, obs, kw, msg):
    with pytest.raises(ValueError, match=msg):
        decode(model, obs, **kw)


def test_an_empty_frozen_prefix_means_nothing_is_frozen(model, obs):
    a = decode(model, obs, frozen=torch.zeros(3, 0, dtype=torch.long))
    assert torch.equal(a["tokens"], decode(model, obs)["tokens"])


def test_a_width_the_vision_stem_cannot_normalize_is_refused_in_the_config():
    with pytest.raises(ValueError, match="d_model=36 must be divisible by 8"):
        tiny_config(d_model=36, n_head=2)


@torch.no_grad()
def test_a_bfloat16_model_decodes(obs):
    """model.to(torch.bfloat16) must not break inference: the image follows the weights' dtype, and the
    float32 commit distributions meet float32 bin centres."""
    from conftest import make_model
    model = make_model().to(torch.bfloat16)
    out = decode(model, obs, horizon=8)
    assert out["actions"].shape == (3, 8, 2) and torch.isfinite(out["actions"].float()).all()

