"""The Reach2D toy world: a solvable expert, deterministic rendering, clear errors."""
import numpy as np
import pytest

from data import reach2d as R


def rollout(seed, policy=None):
    env = R.Reach2D()
    obs = env.reset(seed)
    while True:
        obs, _, terminated, truncated, info = env.step(env.expert() if policy is None else policy(env))
        if terminated or truncated:
            return info, env


@pytest.mark.parametrize("seeds", [range(0, 200), range(R.TRAIN_SEED_MIN, R.TRAIN_SEED_MIN + 100)])
def test_expert_succeeds_on_every_tested_seed(seeds):
    failures = [s for s in seeds if not rollout(s)[0]["is_success"]]
    assert failures == []


def test_the_expert_accelerates_cruises_and_brakes():
    env = R.Reach2D()
    env.reset(3)
    speeds = []
    for _ in range(30):
        _, _, term, _, _ = env.step(env.expert())
        speeds.append(np.linalg.norm(env.vel))
        if term:
            break
    assert speeds[0] <= R.AMAX + 1e-9 and max(speeds) > 3 * speeds[0] and speeds[-1] < R.V_STOP


@pytest.mark.parametrize("seed", range(0, 60))
def test_from_rest_the_expert_never_overshoots(seed):
    """The distance to the goal never grows (beyond a hair) on the way in: the discrete braking curve."""
    env = R.Reach2D()
    env.reset(seed)
    dist = [np.linalg.norm(env.pos - env.goal)]
    for _ in range(R.MAX_STEPS):
        _, _, term, trunc, _ = env.step(env.expert())
        dist.append(np.linalg.norm(env.pos - env.goal))
        if term or trunc:
            break
    assert max(np.diff(dist)) < 0.005 and dist[-1] < 0.01, np.round(dist, 3)


def test_standing_still_fails_and_touching_a_distractor_fails():
    assert not rollout(0, lambda env: np.zeros(2))[0]["is_success"]
    env = R.Reach2D()
    env.reset(0)
    other = [j for j in range(R.N_TARGETS) if j != env.scene["goal"]][0]
    info = None
    for _ in range(R.MAX_STEPS):
        _, _, term, trunc, info = env.step(env.scene["targets"][other] - env.pos)
        if term or trunc:
            break
    assert info["touched_distractor"] and not info["is_success"]


def test_observation_keys_dtypes_and_shapes():
    obs = R.Reach2D().reset(5)
    assert obs["observation.image"].dtype == np.uint8 and obs["observation.image"].shape == (R.IMG, R.IMG, 3)
    assert obs["observation.state"].dtype == np.float32 and obs["observation.state"].shape == (4,)
    assert isinstance(obs["task"], str) and any(c in obs["task"] for c in R.COLOUR_NAMES)


def test_everything_is_deterministic_for_a_seed():
    a, b = R.Reach2D().reset(11), R.Reach2D().reset(11)
    assert np.array_equal(a["observation.image"], b["observation.image"]) and a["task"] == b["task"]
    x = R.training_batch(np.random.default_rng(4), 8, 16)
    y = R.training_batch(np.random.default_rng(4), 8, 16)
    assert all(np.array_equal(x[k], y[k]) for k in ("observation.image", "observation.state", "action"))


def test_targets_appear_in_the_image_only_not_in_the_state():
    """Moving every target changes the image and leaves the state exactly as it was."""
    env = R.Reach2D()
    obs = env.reset(2)
    env.scene = dict(env.scene, targets=env.scene["targets"][::-1].copy())   # same agent, targets moved
    moved = env._obs()
    assert not np.array_equal(moved["observation.image"], obs["observation.image"])
    assert np.array_equal(moved["observation.state"], obs["observation.state"])
    assert np.allclose(obs["observation.state"][:2], env.scene["start"])


@pytest.mark.parametrize("action, msg",
                         [([np.nan, 0.0], "finite"), ([0.1, 0.2, 0.3], "shape"), ([[0.1, 0.2]], "shape")])
def test_a_bad_action_raises_a_clear_error(action, msg):
    env = R.Reach2D()
    env.reset(0)
    with pytest.raises(ValueError, match=msg):
        env.step(action)


def test_speed_is_bounded():
    env = R.Reach2D()
    env.reset(0)
    env.step([5.0, 5.0])
    assert np.linalg.norm(env.vel) <= R.VMAX + 1e-9


def test_training_labels_are_the_clean_experts_next_actions():
    """Even when every rollout is driven by a noisy expert, each of the 16 labels is the clean expert's action
    from the state that the labels before it reach."""
    b = R.training_batch(np.random.default_rng(0), 8, 16, noise_frac=1.0)
    assert b["action"].shape == (8, 16, 2) and b["observation.image"].dtype == np.uint8
    for i in range(8):
        for t, a, expert in _replay(b, i, b["goal"][i].astype(np.float64)):
            np.testing.assert_allclose(a, expert, atol=1e-5)


def _replay(b, i, goal):
    """Yield (t, label, the clipped expert action from the state the labels have reached)."""
    p, v = b["observation.state"][i, :2].astype(np.float64), b["observation.state"][i, 2:].astype(np.float64)
    for t, a in enumerate(b["action"][i].astype(np.float64)):
        yield t, a, R.clip_speed(R.expert_action(p, v, goal))
        p, v = np.clip(p + a, -1, 1), a


@pytest.mark.parametrize("noise", [0.0, 0.03])
def test_a_training_prefix_is_given_and_the_labels_after_it_are_the_experts_correction(noise):
    b = R.training_batch(np.random.default_rng(1), 32, 16, prefix_frac=1.0, prefix_max=8, prefix_noise=noise)
    d = b["action.prefix_steps"]
    assert ((d >= 1) & (d <= 8)).all() and len(set(d.tolist())) > 3
    off_expert = 0
    for i in range(32):
        for t, a, expert in _replay(b, i, b["goal"][i].astype(np.float64)):
            # after the prefix: the expert, from where it got to
            if t >= d[i] or noise == 0:
                np.testing.assert_allclose(a, expert, atol=1e-5)
            else:
                off_expert += not np.allclose(a, expert, atol=1e-5)
    assert (off_expert > 0) == (noise > 0)                       # a perturbed prefix differs from the expert


def test_without_training_prefixes_the_batch_stream_is_unchanged():
    a = R.training_batch(np.random.default_rng(3), 8, 16)
    b = R.training_batch(np.random.default_rng(3), 8, 16, prefix_frac=0.0, prefix_noise=0.0)
    assert all(np.array_equal(a[k], b[k]) for k in ("observation.image", "observation.state", "action"))
    assert not b["action.prefix_steps"].any()


def numpy_sample_scene(seed, n_targets=R.N_TARGETS, min_sep=0.45):
    """The oracle: sample_scene's checks written with numpy arrays, seg_dist and np.linalg.norm."""
    rng = np.random.default_rng(seed)
    while True:
        targets = rng.uniform(-0.8, 0.8, size=(n_targets, 2))
        if (np.linalg.norm(targets[:, None] - targets[None],
                           axis=-1) + np.eye(n_targets) * 9).min() < min_sep:
            continue
        start = rng.uniform(-0.9, 0.9, size=2)
        if np.linalg.norm(targets - start, axis=-1).min() < 0.4:
            continue
        goal = int(rng.integers(n_targets))
        if not all(R.seg_dist(targets[j], start,
                              targets[goal]) > R.R_TARGET + 0.13 for j in range(n_targets) if j != goal):
            continue
        colours = [R.COLOUR_NAMES[i] for i in rng.permutation(len(R.COLOUR_NAMES))[:n_targets]]
        return dict(start=start, targets=targets, colours=colours, goal=goal,
                    task=R.PHRASES[int(rng.integers(len(R.PHRASES)))].format(colours[goal]))


@pytest.mark.parametrize("n_targets, min_sep", [(3, 0.45), (4, 0.39), (4, 0.30)])
def test_a_scene_is_the_numpy_oracles_scene_to_the_last_bit(n_targets, min_sep):
    """sample_scene checks its draws on Python floats for speed; the scenes (evaluation seeds included)
    must be exactly those of the same checks on numpy arrays."""
    seeds = list(range(300)) + list(range(R.TRAIN_SEED_MIN, R.TRAIN_SEED_MIN + 300))
    for seed in seeds:
        a, b = R.sample_scene(seed, n_targets, min_sep), numpy_sample_scene(seed, n_targets, min_sep)
        assert a["start"].tobytes() == b["start"].tobytes()
        assert a["targets"].tobytes() == b["targets"].tobytes()
        assert (a["colours"], a["goal"], a["task"]) == (b["colours"], b["goal"], b["task"])
