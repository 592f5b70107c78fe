"""The detour world: an obstacle on the way, two equally good ways around it, and a hidden coin that picks
one."""
import numpy as np
import pytest

from data import detour as D
from conftest import batch_loss
from data import reach2d as R

SEEDS = range(200)


@pytest.fixture(scope="module")
def scenes():
    return D.sample_scenes(list(SEEDS))


def test_the_expert_succeeds_on_both_sides_of_every_scene(scenes):
    for s in scenes[:60]:
        for coin in (-1.0, 1.0):
            assert D.rollout(s, coin)[1] == "success"


def test_the_expert_succeeds_in_closed_loop_in_the_environment():
    env = R.Reach2D(world="detour")
    for seed in range(20):
        env.reset(seed)
        done, info = False, {}
        while not done:
            _, _, terminated, truncated, info = env.step(env.expert())
            done = terminated or truncated
        assert info["is_success"] and not info["hit_obstacle"], seed


def test_both_sides_occur_about_equally_often(scenes):
    right = np.mean([s["coin"] > 0 for s in scenes])
    assert 0.4 <= right <= 0.6, right                   # 200 fair coins: outside [0.4, 0.6] has p < 0.01


def test_the_two_ways_are_really_different_and_the_coin_picks_the_way(scenes):
    for s in scenes[:30]:
        axis, normal = D.geometry(s["obstacle"], s["targets"][s["goal"]])
        for coin in (-1.0, 1.0):
            path, _ = D.rollout(s, coin)
            lateral = (path - s["obstacle"]) @ normal
            level = np.argmin(np.abs((path - s["obstacle"]) @ axis))      # the step level with the obstacle
            assert np.sign(lateral[level]) == coin and abs(lateral[level]) > D.R_OBS


def test_the_mean_of_the_two_ways_runs_into_the_obstacle(scenes):
    for s in scenes[:60]:
        goal = s["targets"][s["goal"]]
        way = lambda p, v, coin: D.detour_action(p, v, goal, s["obstacle"], coin)
        mean = lambda p, v: 0.5 * (way(p, v, -1.0) + way(p, v, 1.0))
        assert D.rollout(s, 1.0, policy=mean)[1] == "obstacle"


def test_outside_the_band_the_expert_keeps_the_side_it_is_on(scenes):
    s = scenes[0]
    goal = s["targets"][s["goal"]]
    _, normal = D.geometry(s["obstacle"], goal)
    off = s["start"] + 2 * D.BAND * normal                   # on the + side, outside the band
    assert D.side_of(off, s["obstacle"], goal, -1.0) == 1.0   # the coin says -, the position says +
    assert D.side_of(s["start"], s["obstacle"], goal, -1.0) == -1.0   # on the line: the coin decides


def test_everything_is_deterministic_per_seed_and_batched_sampling_agrees():
    a, b = D.sample_scene(7), D.sample_scene(7)
    assert np.array_equal(a["obstacle"], b["obstacle"]) and a["coin"] == b["coin"] and a["task"] == b["task"]
    many = D.sample_scenes([5, 7, 9])
    assert np.array_equal(many[1]["obstacle"], a["obstacle"]) and many[1]["coin"] == a["coin"]
    e1, e2 = R.Reach2D(world="detour"), R.Reach2D(world="detour")
    assert np.array_equal(e1.reset(7)["observation.image"], e2.reset(7)["observation.image"])


def test_the_obstacle_is_drawn_and_the_coin_is_nowhere_in_the_observation():
    env = R.Reach2D(world="detour")
    obs = env.reset(3)
    x, y = env.scene["obstacle"]
    col, row = int((x + 1) / 2 * R.IMG), int((1 - y) / 2 * R.IMG)
    assert tuple(obs["observation.image"][row, col]) == D.OBS_RGB
    env.scene = dict(env.scene, coin=-env.scene["coin"])                  # the other way round
    flipped = env._obs()
    assert all(np.array_equal(obs[k], flipped[k]) for k in ("observation.image", "observation.state"))


def test_touching_the_obstacle_fails_the_episode():
    env = R.Reach2D(world="detour")
    env.reset(0)
    done, info, truncated = False, {}, False
    while not done:                                          # straight at the obstacle
        prev = env.pos.copy()
        _, _, terminated, truncated, info = env.step(R.expert_action(env.pos, env.vel, env.scene["obstacle"]))
        done = terminated or truncated
    assert info["hit_obstacle"] and not info["is_success"] and not info["touched_distractor"]
    assert not truncated and env.t < env.max_steps                      # it ended the episode, there and then
    assert R.seg_dist(env.scene["obstacle"], prev,
                      env.pos) < D.R_OBS <= np.linalg.norm(prev - env.scene["obstacle"])


def test_training_labels_are_the_clean_experts_way_around_on_the_scenes_side():
    b = R.training_batch(np.random.default_rng(0), 16, 16, noise_frac=1.0, world="detour")
    seeds = np.random.default_rng(0).integers(R.TRAIN_SEED_MIN, 2**31 - 1, size=16)
    for i, s in enumerate(D.sample_scenes(seeds)):
        goal = s["targets"][s["goal"]]
        assert np.allclose(goal, b["goal"][i])
        # no camera: as drawn = world
        np.testing.assert_allclose(b["ground.goal"][i], goal, atol=1e-6)
        np.testing.assert_allclose(b["ground.agent"][i], b["observation.state"][i, :2], atol=1e-6)
        p = b["observation.state"][i, :2].astype(np.float64)
        v = b["observation.state"][i, 2:].astype(np.float64)
        for a in b["action"][i].astype(np.float64):
            np.testing.assert_allclose(a,
                                       R.clip_speed(D.detour_action(p, v, goal, s["obstacle"],
                                                                    s["coin"])), atol=1e-5)
            p, v = np.clip(p + a, -1, 1), a


def test_an_unknown_world_is_refused():
    with pytest.raises(ValueError, match="world"):
        R.Reach2D(world="maze")
    with pytest.raises(ValueError, match="world"):
        R.training_batch(np.random.default_rng(0), 2, 16, world="maze")


def test_a_chunk_is_read_as_the_side_it_passes_the_obstacle_on():
    from sample import chunk_side
    env = R.Reach2D(world="detour")
    env.reset(4)
    s = env.scene
    for coin in (-1.0, 1.0):
        path, _ = D.rollout(s, coin)
        assert chunk_side(env, np.diff(path[:17], axis=0)) == coin          # the expert's first 16 steps
    axis, _ = D.geometry(s["obstacle"], env.goal)
    assert chunk_side(env, np.tile(axis * 0.05, (16, 1))) == 0              # straight ahead: no side yet
    # past the obstacle: no side to pick
    env.pos = s["obstacle"] + axis * 0.2
    assert chunk_side(env, np.diff(path[:17], axis=0)) == 0


@pytest.mark.parametrize("augment_frac", [0.0, 1.0])
def test_the_obstacle_answer_is_where_the_image_shows_the_obstacle(monkeypatch, augment_frac):
    from data import augment as A
    from test_augment import centroid
    monkeypatch.setattr(A, "random_sensor", lambda images, rng: images)     # clean pixels, to find the disc
    b = R.training_batch(np.random.default_rng(4), 16, 16, world="detour", augment_frac=augment_frac)
    assert b["ground.obstacle"].shape == (16, 2)
    assert "ground.obstacle" not in R.training_batch(np.random.default_rng(4), 2, 16)
    checked = 0
    for i in range(16):
        image = b["observation.image"][i].copy()
        px = (np.arange(R.IMG) + 0.5) / R.IMG * 2 - 1
        gx, gy = np.meshgrid(px, -px)
        near_agent = np.hypot(gx - b["ground.agent"][i][0],
                              gy - b["ground.agent"][i][1]) < R.R_AGENT + 4 / R.IMG
        image[near_agent] = 0                                            # the agent's blended rim is grey too
        seen = centroid(image, D.OBS_RGB)
        near_agent = np.linalg.norm(b["ground.agent"][i] - seen) < D.R_OBS + R.R_AGENT + 0.05
        if np.abs(seen).max() > 0.75 or near_agent:
            # cut by the border, or the agent on it
            continue
        np.testing.assert_allclose(b["ground.obstacle"][i], seen, atol=0.05)   # within a pixel (0.0625)
        checked += 1
    assert checked >= 8


def test_the_detour_prompt_asks_where_the_obstacle_is_and_states_its_offset_from_the_agent():
    import torch
    from conftest import grounding_of, make_model
    from tbd_grounding import answer_bins
    model = make_model(agent_query=True, obstacle_query=True)
    spans, c = model.spans, model.centres
    # target, agent, obstacle: x y each
    assert spans["goal_queries"].stop - spans["goal_queries"].start == 6
    # their answers, then two offsets
    assert spans["answer"].stop - spans["answer"].start == 10
    answer = torch.tensor([[0.3, 0.2, -0.4, 0.6, 0.5, -0.5]])
    bins = answer_bins(model, grounding_of(model).cfg, answer, torch.zeros(1, 4))[0]
    agent, obstacle = c[bins[2:4]], c[bins[4:6]]
    assert ((c[bins[6:8]] - (c[bins[:2]] - agent) / 2).abs() <= 1 / model.cfg.N_b + 1e-6).all()
    assert ((c[bins[8:10]] - (obstacle - agent) / 2).abs() <= 1 / model.cfg.N_b + 1e-6).all()
    batch = {"observation.image": torch.zeros(1, 32, 32, 3, dtype=torch.uint8),
             "observation.state": torch.zeros(1, 4),
             "task": ["reach the red target"], "action": torch.zeros(1, 16, 2), "ground.goal": answer[:, :2],
             "ground.agent": answer[:, 2:4]}
    with pytest.raises(ValueError, match="ground.obstacle"):
        batch_loss(model, batch)
    assert batch_loss(model, {**batch, "ground.obstacle": answer[:, 4:]})["ground_loss"] > 0
    with pytest.raises(ValueError, match="obstacle_query"):
        make_model(goal_query=False, goal_offset=False, obstacle_query=True)


def test_the_detour_world_trains_with_its_own_defaults_unless_the_command_line_says_otherwise():
    import train
    config = lambda *argv: train.configure(c := {k: getattr(train, k) for k in train.CONFIG_KEYS},
                                           list(argv)) or c
    detour_iters = train.WORLD_DEFAULTS["detour"]["max_iters"]
    assert config("--world=detour")["max_iters"] == detour_iters != train.max_iters
    assert config("--world=detour", "--max_iters=5")["max_iters"] == 5
    assert config()["max_iters"] == train.max_iters
    assert R.WORLD_OPTIONS["detour"]["obstacle_query"]
    assert not R.WORLD_OPTIONS["reach2d"].get("obstacle_query")
    assert "MODEL_DEFAULTS" not in train.CONFIG_KEYS and "WORLD_DEFAULTS" not in train.CONFIG_KEYS
