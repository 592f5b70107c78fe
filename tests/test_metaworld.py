"""The Meta-World world (data/metaworld.py): its contract, unseen evaluation configurations, the experts'
success, a demonstration file round trip and a short training on it. Skipped, with the reason, where
Meta-World is not installed (bash data/metaworld_setup.sh VENV installs it)."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, ROOT_ENV
import sample
from data import metaworld as MW

ok, why = MW.available()
pytestmark = pytest.mark.skipif(not ok, reason=why)


@pytest.fixture(scope="module")
def world():
    w = MW.MetaWorld("push-v3", "test")
    yield w
    w.close()


def test_observations_have_the_lerobot_keys_shapes_and_the_tasks_instruction(world):
    obs = world.reset(MW.EVAL_SEED)
    assert obs["observation.image"].dtype == np.uint8 and obs["observation.image"].shape == (64, 64, 3)
    assert obs["observation.state"].dtype == np.float32 and obs["observation.state"].shape == (39,)
    assert obs["task"] == MW.TASKS["push-v3"]
    assert obs["observation.image"].std() > 5                      # a scene, not a blank frame
    obs2, reward, done, truncated, info = world.step(np.zeros(4))
    assert set(info) == {"is_success"} and not done and not truncated and reward == 0.0
    with pytest.raises(ValueError, match="4 finite values"):
        world.step(np.array([0.0, np.nan, 0.0, 0.0]))


def test_an_unknown_camera_is_refused_by_name():
    with pytest.raises(ValueError, match="camera='cornr' is not one of"):
        MW.MetaWorld("push-v3", "test", camera="cornr")


def test_a_reset_seed_gives_the_same_scene_and_another_seed_another_configuration(world):
    a = world.reset(MW.EVAL_SEED)["observation.state"]
    b = world.reset(MW.EVAL_SEED)["observation.state"]
    c = world.reset(MW.EVAL_SEED + 1)["observation.state"]
    assert np.array_equal(a, b) and not np.allclose(a[-3:], c[-3:])  # the goal (last 3) moves
    # the configuration fixes the scene: seed 50 later is the same episode, so a second evaluation block
    # needs other configurations (split 'test2'), not other reset seeds
    assert np.array_equal(a, world.reset(MW.EVAL_SEED + 50)["observation.state"])


def test_no_evaluation_configuration_is_a_demonstrations_one_nor_the_other_blocks():
    """Distinct, not far: drawer-open's configuration is one number (the drawer's x, 0.2 m of range), which
    50 training draws cover to a few mm, so its nearest test configuration lies 0.01-0.05 mm from a training
    one; the tasks with 2-D goals and objects keep 0.8-23 mm (data/metaworld.py's docstring)."""
    for task in MW.TASKS:
        train = MW.rand_vecs(task, "train")
        for split, other in (("test", "train"), ("test2", "train"), ("test2", "test")):
            assert MW.rand_vecs(task, split).shape == train.shape == (50, train.shape[1])
            margin = MW.unseen_margin(task, split, other)
            assert margin > (1e-6 if task == "drawer-open-v3" else 5e-4), (task, split, other, margin)
    assert list(MW.EVAL_SEEDS) == ["test", "test2"] and min(MW.EVAL_SEEDS.values()) > 100 * 50


@pytest.mark.parametrize("task", list(MW.TASKS))
def test_the_scripted_expert_solves_unseen_configurations(task):
    world = MW.MetaWorld(task, "test")
    for seed in (MW.EVAL_SEED, MW.EVAL_SEED + 7):
        world.reset(seed)
        for _ in range(world.max_steps):
            _, _, done, truncated, info = world.step(world.expert())
            if done or truncated:
                break
        assert info["is_success"], (task, seed)
    world.close()


def test_demonstrations_round_trip_through_the_episode_format_and_train(tmp_path):
    from data.episodes import EpisodeDataset, load_episodes
    path = MW.build_metaworld(str(tmp_path / "mw.npz"), episodes_per_task=1, tasks=("reach-v3", "push-v3"),
                              camera="corner2", log=lambda *a: None)
    a = load_episodes(path)
    assert sorted(np.unique(a["task"])) == sorted([MW.TASKS["reach-v3"], MW.TASKS["push-v3"]])
    assert a["observation.state"].shape[1] == 39 and a["action"].shape[1] == 4
    assert str(a["world"]) == "metaworld" and str(a["camera"]) == "corner2"
    assert np.abs(a["action"]).max() <= 1.0 and list(np.unique(a["episode_index"])) == [0, 1]
    batch = EpisodeDataset(a, horizon=16).batch(np.random.default_rng(0), 4)
    assert batch["action"].shape == (4, 16, 4)
    run = subprocess.run([sys.executable, "train.py", f"--dataset={path}", "--max_iters=3", "--batch_size=4",
                          "--d_model=32", "--n_layer=1", f"--out_dir={tmp_path / 'out'}", "--log_interval=1",
                          "--eval_episodes=0"],
                         cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "D_a=4, D_s=39" in run.stdout and (tmp_path / "out" / "ckpt.pt").exists()
    policy, size, camera = sample.metaworld_load_policy(ckpt=str(tmp_path / "out" / "ckpt.pt"))
    assert camera == "corner2"                       # evaluated through the view it was trained on
    r = sample.metaworld_evaluate(policy, ("reach-v3",), episodes=2, image_size=size, camera=camera,
                                  log=lambda *a: None, max_steps=4)
    assert r["tasks"]["reach-v3"]["episodes"] == 2 and r["chunk_ms_median"] > 0 and size == 64
    assert r["mean_success"] == r["tasks"]["reach-v3"]["success_rate"]


@pytest.mark.parametrize("task", ["push-v3", "reach-v3"])
def test_a_recorded_demonstration_replayed_action_by_action_in_a_fresh_world_succeeds(tmp_path, task):
    """Episode e of a file is configuration e % 50 of the training split, reset with seed e: a fresh world
    reset so and driven by the recorded actions alone, open loop, passes through the recorded states and
    succeeds at the last frame. Kills: recording another configuration or seed than the documented one,
    an action recorded a frame late, a frame dropped."""
    from data.episodes import load_episodes
    a = load_episodes(MW.build_metaworld(str(tmp_path / "mw.npz"), episodes_per_task=2, tasks=(task,),
                                         log=lambda *a: None))
    for e in (0, 1):
        rows = np.flatnonzero(a["episode_index"] == e)
        world = MW.MetaWorld(task, "train")
        obs = world.reset(e)
        for i, row in enumerate(rows):
            np.testing.assert_allclose(obs["observation.state"], a["observation.state"][row], atol=1e-6)
            obs, _, done, truncated, info = world.step(a["action"][row])
            assert done == (i == len(rows) - 1) and not truncated
        assert info["is_success"]
        world.close()


class Scripted:
    """A policy with the interface the rollout calls (reset, select_action on LeRobot's batch): the
    task's scripted expert reading the batch's states, or a still arm (zero actions); it keeps the states
    it was given first."""

    def __init__(self, task=None):
        from metaworld.policies import ENV_POLICY_MAP
        self.expert = ENV_POLICY_MAP[task]() if task else None
        self.first = []

    def reset(self):
        self.first.append(None)

    def select_action(self, batch):
        states = batch["observation.state"].numpy()
        if self.first[-1] is None:
            self.first[-1] = states.copy()
        if self.expert is None:
            return torch.zeros(len(states), 4)
        return torch.tensor(np.clip([self.expert.get_action(s) for s in states], -1, 1))


def test_the_rollout_scores_the_expert_a_success_and_a_still_arm_a_timeout():
    expert = Scripted("reach-v3")
    ends = sample.metaworld_rollout(expert, "reach-v3", episodes=3, batch=2)
    assert [s for s, _ in ends] == [True, True, True] and all(1 < n < 200 for _, n in ends)
    still = sample.metaworld_rollout(Scripted(), "reach-v3", episodes=2, max_steps=15)
    assert still == [(False, 15), (False, 15)]


@pytest.mark.parametrize("split", ["test", "test2"])
def test_rollout_episode_i_runs_configuration_i_of_its_block(split):
    """Its goal (the state's last 3 values) is the i-th configuration of the block, not a training one's."""
    still = Scripted()
    sample.metaworld_rollout(still, "reach-v3", episodes=4, batch=2, max_steps=1, split=split)
    goals = np.concatenate(still.first)[:, -3:]
    test = MW.rand_vecs("reach-v3", split)[:4, -3:]
    assert np.allclose(goals, test, atol=1e-5)
    assert not np.allclose(goals, MW.rand_vecs("reach-v3", "train")[:4, -3:], atol=1e-3)


def test_a_lerobot_policy_runs_the_same_rollout_between_its_processors():
    """LeRobot's ACT (tiny, untrained) between its own processors, as lerobot_plugin/evaluate.Processed
    runs every LeRobot checkpoint: the rollout feeds it the same batches, and each step it returns one
    4-dim action per episode (a still-untrained arm times out)."""
    pytest.importorskip("lerobot")
    sys.path.insert(0, f"{ROOT}/lerobot_plugin")
    from evaluate import Processed
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    features = {"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                "observation.state": PolicyFeature(FeatureType.STATE, (39,))}
    action = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    config = ACTConfig(input_features=features, output_features=action, device="cpu", chunk_size=4,
                       n_action_steps=4, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
                       n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None)
    span = lambda n: {"mean": torch.zeros(n), "std": torch.ones(n), "min": -torch.ones(n),
                      "max": torch.ones(n)}
    stats = {"observation.image": {k: v.view(3, 1, 1) for k, v in span(3).items()},
             "observation.state": span(39), "action": span(4)}
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    policy = Processed(ACTPolicy(config).eval(), pre, post)
    calls = []
    original = policy.select_action
    policy.select_action = lambda batch: calls.append(original(batch)) or calls[-1]
    ends = sample.metaworld_rollout(policy, "reach-v3", episodes=2, batch=2, max_steps=5)
    assert ends == [(False, 5), (False, 5)]
    assert len(calls) == 5 and all(a.shape == (2, 4) and torch.isfinite(a).all() for a in calls)
    assert sample.metaworld_chunk_ms(policy, "reach-v3", repeats=2) > 0
