"""Training-time augmentation (data/augment.py): the labels stay correct under every change of view, and the
grounding answers are what the image shows: the targets relative to the agent as drawn."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from data import augment as A
from data import reach2d as R
from tbd_vla import TBDConfig, Tokenizer, one_edit


def centroid(image, rgb):
    """Arena position of the pixels closest to colour rgb (weighted by closeness): the disc as drawn."""
    w = np.clip(1 - np.abs(image.astype(np.float32) - rgb).max(-1) / 60, 0, 1) ** 2     # [H, W]
    px = (np.arange(R.IMG) + 0.5) / R.IMG * 2 - 1
    gx, gy = np.meshgrid(px, -px)
    return np.array([(w * gx).sum(), (w * gy).sum()]) / w.sum()


def test_augmentation_leaves_states_and_action_labels_unchanged():
    plain = R.training_batch(np.random.default_rng(5), 16, 16, noise_frac=1.0)
    aug = R.training_batch(np.random.default_rng(5), 16, 16, noise_frac=1.0, augment_frac=1.0)
    np.testing.assert_array_equal(plain["observation.state"], aug["observation.state"])
    # world frame: the camera changes nothing
    np.testing.assert_array_equal(plain["action"], aug["action"])
    np.testing.assert_array_equal(plain["goal"], aug["goal"])
    changed = (plain["observation.image"] != aug["observation.image"]).any(axis=(1, 2, 3))
    assert changed.all()                                                   # every sample's view changed


def test_the_offset_the_image_shows_is_the_worlds_turned_and_zoomed_but_never_shifted():
    plain = R.training_batch(np.random.default_rng(5), 64, 16)
    aug = R.training_batch(np.random.default_rng(5), 64, 16, augment_frac=1.0)
    world = plain["goal"] - plain["observation.state"][:, :2]
    drawn = aug["ground.goal"] - aug["ground.agent"]
    # not clipped
    inside = (np.abs(aug["ground.goal"]) < 1).all(-1) & (np.abs(aug["ground.agent"]) < 1).all(-1)
    far = inside & (np.linalg.norm(world, axis=-1) > 0.1)
    ratio = np.linalg.norm(drawn, axis=-1)[far] / np.linalg.norm(world, axis=-1)[far]
    # only zoomed ...
    assert far.sum() > 20 and ((ratio > 1 - A.ZOOM - 1e-4) & (ratio < 1 + A.ZOOM + 1e-4)).all()
    cos = (drawn * world).sum(-1)[far] / (np.linalg.norm(drawn, axis=-1) * np.linalg.norm(world,
                                                                                          axis=-1))[far]
    assert (cos > np.cos(A.ANGLE) - 1e-4).all()                              # ... and turned by at most ANGLE
    # the positions themselves moved
    assert not np.allclose(aug["ground.agent"], plain["ground.agent"], atol=0.01)


@pytest.mark.parametrize("augment_frac", [0.0, 1.0])
def test_grounding_answers_are_where_the_image_shows_the_discs(monkeypatch, augment_frac):
    monkeypatch.setattr(A, "random_sensor", lambda images, rng: images)     # clean pixels, to find the discs
    b = R.training_batch(np.random.default_rng(2), 24, 16, augment_frac=augment_frac)
    seeds = np.random.default_rng(2).integers(R.TRAIN_SEED_MIN, 2**31 - 1, size=24)
    checked = 0
    for i, seed in enumerate(seeds):
        s = R.sample_scene(int(seed))
        agent = centroid(b["observation.image"][i], R.AGENT_RGB)
        for j, colour in enumerate(s["colours"]):
            k = R.COLOUR_NAMES.index(colour)
            target = centroid(b["observation.image"][i], R.COLOURS[colour])
            if max(np.abs(target).max(),
                   np.abs(agent).max()) > 0.8 or np.linalg.norm(target - agent) < 2 * (R.R_TARGET
                                                                                       + R.R_AGENT):
                # a disc cut by the border, or overlapping
                continue
            np.testing.assert_allclose(b["ground.xy"][i, k], target, atol=0.05)   # within a pixel (0.0625)
            np.testing.assert_allclose(b["ground.agent"][i], agent, atol=0.05)
            if j == s["goal"]:
                np.testing.assert_allclose(b["ground.goal"][i], b["ground.xy"][i, k], atol=1e-6)
            checked += 1
    assert checked > 30


def test_sensor_augmentation_keeps_the_image_format_and_changes_the_pixels():
    images = R.training_batch(np.random.default_rng(0), 6, 16)["observation.image"]
    out = A.random_sensor(images, np.random.default_rng(1))
    assert out.dtype == np.uint8 and out.shape == images.shape
    assert (out != images).any(axis=(1, 2, 3)).all()
    assert np.abs(out.astype(float) - images).mean() < 20                    # noisy, not a different scene


@settings(max_examples=40)
@given(st.integers(0, 2**31 - 1))
def test_rephrased_instructions_name_the_goal_colour_and_fit_the_prompt(seed):
    tok = Tokenizer(TBDConfig(words=R.VOCAB))
    b = R.training_batch(np.random.default_rng(seed), 8, 16, rephrase_frac=1.0, filler_frac=1.0)
    seeds = np.random.default_rng(seed).integers(R.TRAIN_SEED_MIN, 2**31 - 1, size=8)
    for task, s in zip(b["task"], (R.sample_scene(int(x)) for x in seeds)):
        ids = tok.encode_text(task)
        colours = [w for w in task.split() if w in R.COLOUR_NAMES]
        assert colours == [s["colours"][s["goal"]]], task                  # the goal's colour, named once
        assert len(ids) <= tok.cfg.max_text
        made_up = [w for w in tok.words_of(task) if w not in tok.word_id]
        typo = [k for k in R.VOCAB if len(k) >= 3 and one_edit(k, made_up[0])] if len(made_up) == 1 else []
        assert len(made_up) == 1, task                                       # one made-up word ...
        # hashed, unless a typo
        assert sum(i < tok.cfg.unknown_buckets for i in ids) == (len(typo) != 1), task


def test_held_out_phrasings_share_no_form_verb_or_noun_with_training():
    assert not set(A.HELD_OUT_FORMS) & set(A.FORMS)
    assert not set(A.HELD_OUT_VERBS) & set(A.VERBS) and not set(A.HELD_OUT_NOUNS) & set(A.NOUNS)
    assert all(p.format("{c}") in [f.format(v=v, c="{c}",
                                            n=n) for f in A.FORMS for v in A.VERBS for n in A.NOUNS]
               # the scenes' phrasings are training ones
               for p in R.PHRASES)
