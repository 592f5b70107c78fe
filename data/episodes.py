"""An on-disk episode format, so the same model trains on anyone's demonstrations (numpy only).

One `.npz` file holds every frame of every episode, in episode order, with LeRobot-style keys:

    observation.image  uint8   [F, H, W, 3]   H == W, a multiple of 8
    observation.state  float32 [F, D_s]       1 <= D_s <= 16
    action             float32 [F, D_a]       1 <= D_a <= 8; the action taken at that frame
    task               str     [F]            the instruction (constant within an episode)
    episode_index      int64   [F]            0, 0, ..., 1, 1, ...
    frame_index        int64   [F]            0, 1, 2, ... within each episode
    ground.goal        float32 [F, 2]         optional: the named target's position in [-1, 1]
    world              str     []             optional: "reach2d" lets train.py evaluate in closed loop

A training sample is one frame and the chunk of the next H_p actions of its episode; past the episode's
end the chunk repeats the last action (the agent holds still). Without `ground.goal` the model trains
without the grounding objective (goal_query=False).
"""
import os

import numpy as np

from data import reach2d as R

REQUIRED = {"observation.image": np.uint8, "observation.state": np.float32, "action": np.float32,
            "episode_index": np.int64, "frame_index": np.int64}
LIMITS = {"D_s": 16, "D_a": 8}


def write_episodes(path, frames):
    """frames: dict of the keys above (arrays with one row per frame). Written without pickling."""
    arrays = {k: np.asarray(v) for k, v in frames.items()}
    arrays["task"] = np.asarray(frames["task"], dtype=str)
    check(arrays, path)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def load_episodes(path):
    """Read and check a file; returns the dict of arrays. Errors name the key (and the episode)."""
    if not os.path.exists(path):
        raise ValueError(f"no episode file at {path}")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    check(arrays, path)
    return arrays


def check(a, path="episodes"):
    for key, dtype in REQUIRED.items():
        if key not in a:
            raise ValueError(f"{path}: missing key {key!r} (required: {sorted(REQUIRED) + ['task']})")
        if a[key].dtype != dtype:
            raise ValueError(f"{path}: {key!r} must be {np.dtype(dtype).name}, got {a[key].dtype}")
    if "task" not in a or a["task"].dtype.kind != "U":
        raise ValueError(f"{path}: missing key 'task' (one instruction string per frame)")
    F = len(a["action"])
    for key in list(REQUIRED) + ["task"] + (["ground.goal"] if "ground.goal" in a else []):
        if len(a[key]) != F:
            raise ValueError(f"{path}: {key!r} has {len(a[key])} rows but 'action' has {F}")
    img = a["observation.image"]
    if img.ndim != 4 or img.shape[3] != 3 or img.shape[1] != img.shape[2] or img.shape[1] % 8:
        raise ValueError(f"{path}: 'observation.image' must be [F, H, H, 3] with H a multiple of 8, got {list(img.shape)}")
    for key, name in (("observation.state", "D_s"), ("action", "D_a")):
        if a[key].ndim != 2 or not 1 <= a[key].shape[1] <= LIMITS[name]:
            raise ValueError(f"{path}: {key!r} must be [F, {name}] with 1 <= {name} <= {LIMITS[name]}, got {list(a[key].shape)}")
    if "ground.goal" in a and (a["ground.goal"].dtype != np.float32 or a["ground.goal"].shape[1:] != (2,)):
        raise ValueError(f"{path}: 'ground.goal' must be float32 [F, 2]")
    ep, fr = a["episode_index"], a["frame_index"]
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        if not np.array_equal(rows, np.arange(rows[0], rows[0] + len(rows))):
            raise ValueError(f"{path}: episode {e}: its frames are not contiguous")
        if not np.array_equal(fr[rows], np.arange(len(rows))):
            raise ValueError(f"{path}: episode {e}: 'frame_index' must run 0, 1, 2, ...")
        for key in ("observation.state", "action") + (("ground.goal",) if "ground.goal" in a else ()):
            if not np.isfinite(a[key][rows]).all():
                raise ValueError(f"{path}: episode {e}: {key!r} contains NaN or inf")
        if len(set(a["task"][rows])) != 1:
            raise ValueError(f"{path}: episode {e}: 'task' changes within the episode")


class EpisodeDataset:
    """Random training samples from a loaded file: frames, and the chunk of the next `horizon` actions."""

    def __init__(self, arrays, horizon):
        self.a, self.horizon = arrays, horizon
        _, first, inverse, counts = np.unique(arrays["episode_index"], return_index=True, return_inverse=True,
                                              return_counts=True)
        self.last = (first + counts - 1)[inverse]      # each frame's episode's last frame (episodes are contiguous)

    @property
    def dims(self):
        return {"D_a": self.a["action"].shape[1], "D_s": self.a["observation.state"].shape[1],
                "image_size": self.a["observation.image"].shape[1]}

    def batch(self, rng, n):
        """The same dict as reach2d.training_batch (ground_* only when the file has them)."""
        idx = rng.integers(0, len(self.a["action"]), size=n)
        steps = np.minimum(idx[:, None] + np.arange(self.horizon)[None], self.last[idx][:, None])   # [n, H_p]
        out = {"image": self.a["observation.image"][idx], "state": self.a["observation.state"][idx],
               "action": self.a["action"][steps], "task": [str(t) for t in self.a["task"][idx]]}
        if "ground.goal" in self.a:
            out["ground_goal"] = self.a["ground.goal"][idx]
        return out


def build_reach2d(path, episodes=400, noise_frac=0.6, noise_std=0.02, seed=0):
    """The toy world's demonstrations in this format: expert rollouts from training seeds."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observation.image", "observation.state", "action", "task", "episode_index",
                            "frame_index", "ground.goal")}
    for e in range(episodes):
        env = R.Reach2D()
        obs = env.reset(int(rng.integers(R.TRAIN_SEED_MIN, 2**31 - 1)))
        noisy = rng.random() < noise_frac
        for t in range(R.MAX_STEPS):
            a = env.expert()                                        # the label: the clean expert's action
            for k, v in (("observation.image", obs["observation.image"]), ("observation.state", obs["observation.state"]),
                         ("action", a.astype(np.float32)), ("task", obs["task"]), ("episode_index", e),
                         ("frame_index", t), ("ground.goal", env.goal.astype(np.float32))):
                cols[k].append(v)
            obs, _, term, trunc, _ = env.step(a + noisy * rng.normal(0, noise_std, 2))
            if term or trunc:
                break
    frames = {k: np.stack(v) if k != "task" else v for k, v in cols.items()}
    frames["episode_index"] = frames["episode_index"].astype(np.int64)
    frames["frame_index"] = frames["frame_index"].astype(np.int64)
    frames["world"] = np.asarray("reach2d")
    write_episodes(path, frames)
    return path
