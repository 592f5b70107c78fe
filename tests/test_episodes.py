"""Your own demonstrations: the .npz episode format, its checks, and training on a second tiny world."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import ROOT, ROOT_ENV, decode, grounding_of, load
from data import episodes as E
from data import reach2d as R
from data.episodes import EpisodeDataset, build_reach2d, load_episodes, write_episodes


def gripper_world(n_episodes=4, T=10, seed=0):
    """A second world: 16x16 images, D_s=3, D_a=3 (dx, dy, and a gripper that closes half way), no
    grounding."""
    rng = np.random.default_rng(seed)
    F = n_episodes * T
    grip = np.where(np.arange(T) < T // 2, 1.0, -1.0)
    return {"observation.image": rng.integers(0, 256, (F, 16, 16, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=(F, 3)).astype(np.float32),
            "action": np.concatenate([np.c_[rng.normal(0, 0.1, (T, 2)),
                                            grip] for _ in range(n_episodes)]).astype(np.float32),
            "task": [f"pick the {'cube' if e % 2 else 'ball'}" for e in range(n_episodes) for _ in range(T)],
            "episode_index": np.repeat(np.arange(n_episodes), T).astype(np.int64),
            "frame_index": np.tile(np.arange(T), n_episodes).astype(np.int64)}


def test_training_on_a_file_with_three_action_dims_works_end_to_end(tmp_path):
    path, out = tmp_path / "grip.npz", tmp_path / "run"
    write_episodes(path, gripper_world())
    r = subprocess.run([sys.executable, "train.py", f"--dataset={path}", f"--out_dir={out}", "--max_iters=3",
                        "--batch_size=4", "--d_model=32", "--n_layer=1", "--H_p=8", "--H_a=4",
                        "--log_interval=1"],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "D_a=3, D_s=3, image 16px, grounding labels: no" in r.stdout and "success" not in r.stdout
    model, _ = load(str(out / "ckpt.pt"))
    assert (model.cfg.D_a, model.cfg.D_s, model.cfg.image_size, grounding_of(model)) == (3, 3, 16, None)
    a = load_episodes(path)
    chunk = decode(model.eval(), {"observation.image": torch.from_numpy(a["observation.image"][:1]),
                                  "observation.state": torch.from_numpy(a["observation.state"][:1]),
                                  "task": "pick the cube"})
    assert chunk["actions"].shape == (1, 4, 3) and "grounding_passes" not in chunk
    lo, hi = model.action_lo.numpy(), model.action_hi.numpy()
    assert np.allclose(lo, a["action"].min(0)) and np.allclose(hi, a["action"].max(0))  # stats from the file


def test_the_toy_worlds_demos_use_the_same_format(tmp_path):
    path = build_reach2d(tmp_path / "reach.npz", episodes=3)
    a = load_episodes(path)
    assert str(a["world"]) == "reach2d" and a["observation.image"].shape[1:] == (32, 32,
                                                                                 3) and "ground.goal" in a
    ds = EpisodeDataset(a, horizon=16)
    b = ds.batch(np.random.default_rng(0), 8)
    assert b["action"].shape == (8, 16, 2) and b["ground.goal"].shape == (8, 2)
    # a chunk drawn near an episode's end marks the steps past it in action_is_pad, and never reads the next
    # episode (its filler is the episode's own last action, which the loss never sees)
    ends = {e: np.flatnonzero(a["episode_index"] == e)[-1] for e in np.unique(a["episode_index"])}
    rng = np.random.default_rng(1)
    padded = 0
    for _ in range(20):
        b = ds.batch(rng, 16)
        for i in range(16):
            frame = int(np.flatnonzero((a["observation.state"] == b["observation.state"][i]).all(1))[0])
            end = ends[a["episode_index"][frame]]
            steps = frame + np.arange(16)
            assert np.array_equal(b["action_is_pad"][i], steps > end), (frame, end)
            assert np.array_equal(b["action"][i], a["action"][np.minimum(steps, end)]), (frame, end)
            padded += b["action_is_pad"][i].any()
    assert padded > 0                                             # the draws did reach episodes' ends


@pytest.mark.parametrize("break_it, msg", [
    (lambda f: f.pop("action"), "missing key 'action'"),
    (lambda f: f.update(action=f["action"][:-1]), "'action' has"),
    (lambda f: f.update({"observation.state": f["observation.state"].astype(np.float64)}),
     "'observation.state' must be float32"),
    (lambda f: f.update(frame_index=f["frame_index"][::-1].copy()), "episode 0: 'frame_index'"),
    (lambda f: f["action"].__setitem__((12, 1), np.nan), "episode 1: 'action' contains NaN"),
    (lambda f: f.update({"observation.image": f["observation.image"][:, :12]}),
     "'observation.image' must be"),
])
def test_a_malformed_file_is_refused_naming_the_key_and_episode(tmp_path, break_it, msg):
    frames = gripper_world()
    break_it(frames)
    with pytest.raises(ValueError, match=msg):
        write_episodes(tmp_path / "bad.npz", frames)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="no episode file"):
        load_episodes(tmp_path / "nope.npz")


def test_an_empty_truncated_or_foreign_file_is_refused_with_a_message_that_names_it(tmp_path):
    frames = gripper_world()
    empty = {k: v[:0] for k, v in frames.items()}
    np.savez(tmp_path / "empty.npz", **empty)
    with pytest.raises(ValueError, match="empty.npz: holds no frames"):
        load_episodes(tmp_path / "empty.npz")
    write_episodes(tmp_path / "good.npz", frames)
    data = open(tmp_path / "good.npz", "rb").read()
    open(tmp_path / "cut.npz", "wb").write(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.npz is not a readable .npz episode file"):
        load_episodes(tmp_path / "cut.npz")
    open(tmp_path / "notes.npz", "w").write("not an archive")
    with pytest.raises(ValueError, match="notes.npz is not a readable .npz episode file"):
        load_episodes(tmp_path / "notes.npz")
    np.savez(tmp_path / "objects.npz", **{**frames, "task": np.array(list(frames["task"]), dtype=object)})
    with pytest.raises(ValueError, match="objects.npz: holds pickled"):
        load_episodes(tmp_path / "objects.npz")


def test_a_shifted_frame_moves_its_drawn_positions_by_as_much_as_the_pixels_moved():
    from test_augment import centroid
    sc = R.sample_scene(3)
    image = R.render(sc["start"][None], sc["targets"][None], [sc["colours"]])
    shifted, moved = E.shift_images(np.repeat(image, 12, 0), np.random.default_rng(0), E.SHIFT_PX)
    assert len({tuple(m) for m in moved}) > 3
    for img, m in zip(shifted, moved):
        np.testing.assert_allclose(centroid(img, R.AGENT_RGB) - centroid(image[0], R.AGENT_RGB), m, atol=0.01)


def test_an_augmented_file_frame_shows_its_discs_where_its_grounding_labels_say(tmp_path, monkeypatch):
    """The file path's camera (turn, zoom, pixel shift) moves the ground.* positions with the image."""
    from data import augment as A
    from test_augment import centroid
    monkeypatch.setattr(A, "random_sensor", lambda images, rng: images)     # clean pixels, to find the discs
    data = EpisodeDataset(load_episodes(build_reach2d(tmp_path / "toy.npz", episodes=6)), 16,
                          augment_frac=1.0)
    b, checked = data.batch(np.random.default_rng(0), 48), 0
    plain = EpisodeDataset(data.a, 16).batch(np.random.default_rng(0), 48)
    assert not np.allclose(b["ground.agent"], plain["ground.agent"], atol=0.01)   # the positions moved
    for i in range(48):
        with np.errstate(invalid="ignore"):
            agent = centroid(b["observation.image"][i], R.AGENT_RGB)
        for k, colour in enumerate(R.COLOUR_NAMES):
            if not b["ground.present"][i, k]:
                continue
            target = centroid(b["observation.image"][i], R.COLOURS[colour])
            near = np.linalg.norm(target - b["ground.agent"][i]) < 2 * (R.R_TARGET + R.R_AGENT)
            if np.abs(target).max() > 0.75 or np.abs(b["ground.agent"][i]).max() > 0.75 or near:
                # a disc cut by the border, or overlapping
                continue
            np.testing.assert_allclose(b["ground.xy"][i, k], target, atol=0.05)   # within a pixel (0.0625)
            # the small agent disc can blur below the match
            if np.isfinite(agent).all():
                np.testing.assert_allclose(b["ground.agent"][i], agent, atol=0.05)
            checked += 1
    assert checked > 30


def test_colour_labels_need_all_three_keys(tmp_path):
    path = E.build_reach2d(str(tmp_path / "d.npz"), episodes=2)
    a = E.load_episodes(path)
    assert a["ground.xy"].shape[1:] == (4, 2) and list(a["ground.colours"]) == list(R.COLOUR_NAMES)
    del a["ground.present"]
    with pytest.raises(ValueError, match="colour labels need all of"):
        E.check(a)


def two_camera_file(tmp_path, with_stats=True):
    """The gripper world filmed by two cameras of other sizes (LeRobot's keys), with LeRobot-style stats."""
    frames = gripper_world()
    rng, F = np.random.default_rng(1), len(frames["action"])
    frames.pop("observation.image")
    frames["observation.images.top"] = rng.integers(0, 256, (F, 24, 40, 3), dtype=np.uint8)
    frames["observation.images.wrist"] = rng.integers(0, 256, (F, 48, 48, 3), dtype=np.uint8)
    if with_stats:
        frames.update({"stats.observation.state.min": np.full(3, -5, np.float32),
                       "stats.observation.state.max": np.full(3, 5, np.float32),
                       "stats.action.min": np.full(3, -2, np.float32),
                       "stats.action.max": np.full(3, 2, np.float32)})
    write_episodes(tmp_path / "cams.npz", frames)
    return tmp_path / "cams.npz", frames


def test_a_file_with_two_cameras_and_stats_trains_a_two_camera_model(tmp_path):
    path, frames = two_camera_file(tmp_path)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "train.py", f"--dataset={path}", f"--out_dir={out}", "--max_iters=2",
                        "--batch_size=4", "--d_model=32", "--n_layer=1", "--H_p=8", "--H_a=4",
                        "--image_size=16"],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    model, _ = load(str(out / "ckpt.pt"))
    assert model.cfg.cameras == ("top", "wrist") and model.cfg.image_size == 16
    assert model.action_lo.tolist() == [-2] * 3 and model.state_hi.tolist() == [5] * 3      # the file's stats
    b = EpisodeDataset(load_episodes(path), 8).batch(np.random.default_rng(0), 2)
    cams = {k for k in b if k.startswith("observation.image")}
    assert cams == {"observation.images.top", "observation.images.wrist"}
    assert b["observation.images.top"].shape == (2, 24, 40, 3)


@pytest.mark.parametrize("break_it, msg", [
    (lambda f: f.update({"observation.image": f["observation.images.top"]}), "not both"),
    (lambda f: f.pop("stats.action.max"), "'stats.action.max' is not one"),
    (lambda f: f.update({"stats.action.min": np.zeros(2, np.float32)}), "'stats.action.min' is not one"),
    (lambda f: f.update({"observation.images.top": f["observation.images.top"][..., :1]}),
     "'observation.images.top' must be uint8"),
])
def test_a_malformed_camera_or_stats_key_is_named(tmp_path, break_it, msg):
    _, frames = two_camera_file(tmp_path)
    break_it(frames)
    with pytest.raises(ValueError, match=msg):
        write_episodes(tmp_path / "bad.npz", frames)


def test_any_action_and_state_size_the_model_takes_goes_in_a_file(tmp_path):
    """A bimanual arm: 14-dim state and action (the file format once stopped at D_a = 8 and D_s = 16)."""
    f = gripper_world(n_episodes=2, T=6)
    f["observation.state"] = np.random.default_rng(0).normal(size=(12, 20)).astype(np.float32)
    f["action"] = np.random.default_rng(1).normal(size=(12, 14)).astype(np.float32)
    write_episodes(tmp_path / "arm.npz", f)
    assert E.file_dims(load_episodes(tmp_path / "arm.npz"))["D_a"] == 14


def test_a_task_longer_than_max_text_stops_the_run_before_the_first_step_naming_the_option(tmp_path):
    f = gripper_world(n_episodes=2, T=6)
    f["task"] = ["pick the ball"] * 6 + ["pick up the small red ball that lies on the left of the blue cube "
                                         "now"] * 6
    write_episodes(tmp_path / "long.npz", f)
    r = subprocess.run([sys.executable, "train.py", f"--dataset={tmp_path / 'long.npz'}",
                        f"--out_dir={tmp_path}",
                        "--max_iters=3", "--batch_size=4", "--d_model=32", "--n_layer=1", "--H_p=8",
                        "--H_a=4"],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "step " not in r.stdout
    message = "is 16 words, more than the model's max_text=12; train with --max_text=16"
    assert message in r.stderr, r.stderr[-500:]


class FakeLeRobotDataset:
    """LeRobot's dataset surface (v3: meta.episodes bounds; float [3, H, W] images in [0, 1]; a string task),
    with a depth camera, recording which frames were read and the numpy memory in use when each was."""

    def __init__(self, episodes=(5, 7, 4), size=(24, 40)):
        import tracemalloc
        self.tracemalloc = tracemalloc
        ends = np.cumsum(episodes)
        self.meta = type("Meta", (), {})()
        self.meta.camera_keys = ["observation.images.top", "observation.images.wrist",
                                 "observation.images.depth"]
        self.meta.features = {"observation.images.top": {"dtype": "video", "shape": (3, *size)},
                              "observation.images.wrist": {"dtype": "video", "shape": (3, 16, 16)},
                              "observation.images.depth": {"dtype": "video", "shape": (1, *size),
                                                           "info": {"video.is_depth_map": True}}}
        self.meta.episodes = {"dataset_from_index": list(ends - np.array(episodes)),
                              "dataset_to_index": list(ends)}
        self.meta.stats = {"observation.state": {"min": -np.ones(14), "max": np.ones(14)},
                           "action": {"min": -2 * np.ones(7), "max": 2 * np.ones(7)}}
        self.episode_of = np.repeat(np.arange(len(episodes)), episodes)
        self.size = size
        self.read = []

    def __len__(self):
        return len(self.episode_of)

    def __getitem__(self, i):
        self.read.append(i)
        g = torch.Generator().manual_seed(i)
        e = int(self.episode_of[i])
        return {"observation.images.top": torch.rand(3, *self.size, generator=g),
                "observation.images.wrist": torch.rand(3, 16, 16, generator=g),
                "observation.images.depth": torch.rand(1, *self.size, generator=g),
                "observation.state": torch.rand(14, generator=g) * 2 - 1,
                "action": torch.rand(7, generator=g) * 4 - 2,
                "task": ["pick up the cube", "open the drawer"][e % 2], "episode_index": torch.tensor(e),
                "frame_index": torch.tensor(i - self.meta.episodes["dataset_from_index"][e])}


def test_a_lerobot_dataset_streams_to_a_file_episode_by_episode_without_its_depth_camera(tmp_path):
    ds = FakeLeRobotDataset()
    said = []
    E.from_lerobot(ds, str(tmp_path / "robot.npz"), log=said.append)
    assert ds.read == list(range(len(ds)))                          # every frame once, in order
    assert any("skipping the depth camera 'observation.images.depth'" in m for m in said)
    a = load_episodes(tmp_path / "robot.npz")
    assert E.camera_keys(a) == ["observation.images.top", "observation.images.wrist"]
    assert a["observation.images.top"].shape == (16, 24, 40,
                                                 3) and a["observation.images.top"].dtype == np.uint8
    assert a["episode_index"].tolist() == ds.episode_of.tolist()
    assert a["frame_index"].tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 5, 6, 0, 1, 2, 3]
    frame = ds[9]
    np.testing.assert_array_equal(a["observation.images.top"][9],
                                  (frame["observation.images.top"].permute(1, 2, 0).numpy() * 255).round())
    np.testing.assert_allclose(a["action"][9], frame["action"].numpy())
    assert a["task"][9] == "open the drawer" and a["stats.action.max"].tolist() == [2.0] * 7


class UInt8Frames(FakeLeRobotDataset):
    """The stand-in's frames as uint8 [3, H, W], as uint8 storage or a user's transform gives them."""

    def __getitem__(self, i):
        f = super().__getitem__(i)
        return {k: (v * 255).round().to(torch.uint8) if k.startswith("observation.images.") else v
                for k, v in f.items()}


def test_uint8_frames_are_taken_as_uint8_not_scaled_again(tmp_path):
    """Once, each uint8 pixel came out multiplied by 255 again and wrapped (30 became 226)."""
    E.from_lerobot(FakeLeRobotDataset(), str(tmp_path / "float.npz"), log=lambda m: None)
    E.from_lerobot(UInt8Frames(), str(tmp_path / "uint8.npz"), log=lambda m: None)
    a = load_episodes(tmp_path / "float.npz")
    b = load_episodes(tmp_path / "uint8.npz")
    for k in ("observation.images.top", "observation.images.wrist"):
        assert np.array_equal(a[k], b[k]), k


class Subset(FakeLeRobotDataset):
    """LeRobot v3 opened with episodes=[...]: meta.episodes still lists every episode with its absolute
    bounds; dataset[i] counts the chosen episodes' frames from 0."""

    def __init__(self, chosen, **kw):
        super().__init__(**kw)
        self.episodes = chosen
        self.rows = np.flatnonzero(np.isin(self.episode_of, sorted(chosen)))

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        return super().__getitem__(int(self.rows[i]))


def test_an_episodes_subset_reads_its_own_frames(tmp_path):
    full = FakeLeRobotDataset(episodes=(5, 7, 4, 6))
    E.from_lerobot(full, str(tmp_path / "all.npz"), log=lambda m: None)
    E.from_lerobot(Subset([3, 1], episodes=(5, 7, 4, 6)), str(tmp_path / "sub.npz"), log=lambda m: None)
    a = load_episodes(tmp_path / "all.npz")
    b = load_episodes(tmp_path / "sub.npz")
    rows = np.isin(a["episode_index"], [1, 3])
    for k in ("observation.images.top", "observation.state", "action", "task", "frame_index"):
        assert np.array_equal(a[k][rows], b[k]), k
    assert b["episode_index"].tolist() == [0] * 7 + [1] * 6


def test_a_dataset_with_delta_timestamps_is_refused_with_the_fix(tmp_path):
    ds = FakeLeRobotDataset()
    ds.delta_timestamps = {"action": [0.0, 0.1]}
    with pytest.raises(ValueError, match="without delta_timestamps"):
        E.from_lerobot(ds, str(tmp_path / "x.npz"), log=lambda m: None)


def test_the_converter_holds_one_episode_in_memory_not_the_dataset(tmp_path):
    """Its peak numpy memory (tracemalloc) does not grow with the number of episodes: 24 episodes need no more
    than 6 (a converter that gathered the dataset first would need 4 times as much)."""
    import tracemalloc

    def peak(n):
        ds = FakeLeRobotDataset(episodes=(20,) * n, size=(128, 128))
        tracemalloc.start()
        E.from_lerobot(ds, str(tmp_path / f"big{n}.npz"), log=lambda m: None)
        top = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return top
    few = peak(6)
    assert peak(24) < 1.25 * few, few


def test_a_repointed_instruction_names_another_target_in_the_scene_and_trains_only_the_grounding(tmp_path):
    a = load_episodes(build_reach2d(tmp_path / "reach.npz", episodes=4))
    colours = [str(c) for c in a["ground.colours"]]
    rng = np.random.default_rng(0)
    before = EpisodeDataset(a, horizon=16).batch(np.random.default_rng(3), 64)
    after = {k: v.copy() if isinstance(v, np.ndarray) else list(v) for k, v in before.items()}
    E.repoint(after, colours, rng, 0.5)
    moved = [i for i in range(64) if after["task"][i] != before["task"][i]]
    assert 16 < len(moved) < 48                                     # about half
    for i in range(64):
        if i not in moved:
            assert np.array_equal(after["ground.goal"][i], before["ground.goal"][i])
            assert not after["action_is_pad"][i].all()
            continue
        old = [w for w in before["task"][i].split() if w in colours]
        new = [w for w in after["task"][i].split() if w in colours]
        assert len(new) == 1 and new != old and after["ground.present"][i, colours.index(new[0])]
        assert np.array_equal(after["ground.goal"][i], after["ground.xy"][i, colours.index(new[0])])
        assert after["action_is_pad"][i].all()                      # its recorded actions go elsewhere
    # the dataset applies it only where the file says where every colour is
    no_colours = {k: v for k, v in a.items() if k not in E.COLOUR_KEYS}
    assert EpisodeDataset(no_colours, 16, repoint_frac=0.5).repoint_frac == 0.0
    assert EpisodeDataset(a, 16, repoint_frac=0.5).repoint_frac == 0.5


def test_a_file_trains_file_iters_by_default_and_the_command_line_wins(tmp_path):
    import train
    path = tmp_path / "grip.npz"
    write_episodes(path, gripper_world())

    def config(*argv):
        c = {k: getattr(train, k) for k in train.CONFIG_KEYS}
        train.configure(c, list(argv), train.MODEL_KEYS)
        return c
    assert config(f"--dataset={path}")["max_iters"] == train.FILE_ITERS > train.max_iters
    assert config(f"--dataset={path}", "--max_iters=7")["max_iters"] == 7
    assert config()["max_iters"] == train.max_iters                        # fresh scenes: unchanged


def test_state_noise_moves_the_state_by_its_share_of_each_range_and_leaves_the_labels(tmp_path):
    a = load_episodes(build_reach2d(str(tmp_path / "d.npz"), episodes=4))
    clean = EpisodeDataset(a, horizon=16).batch(np.random.default_rng(0), 256)
    noisy = EpisodeDataset(a, horizon=16, state_noise=0.1).batch(np.random.default_rng(0), 256)
    assert np.array_equal(clean["action"], noisy["action"])               # the same frames, the same labels
    span = a["observation.state"].max(0) - a["observation.state"].min(0)
    ratio = (noisy["observation.state"] - clean["observation.state"]).std(0) / span
    assert np.allclose(ratio, 0.1, rtol=0.25), ratio
