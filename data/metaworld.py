"""Meta-World (MuJoCo manipulation, Yu et al. 2019) as a world of this project: a benchmark it did not write.

The same contract as data/reach2d.py: LeRobot keys (`observation.image` from one camera, `observation.state`
the task's 39-dim observation, which holds the goal, and an instruction per task), a gymnasium-style
`step` with `info["is_success"]`, and the task's scripted expert, which records demonstrations into the
project's `.npz` episode format (data/episodes.py).

Which configurations (a task's goal and object positions, its `rand_vec`):
- demonstrations: the 50 training configurations of `metaworld.MT1(task, seed=0)`, episode e on
  configuration e % 50, the reset seeded by e;
- evaluation, block 1 (split 'test'): the 50 test configurations of `metaworld.ML1(task, seed=0)`,
  Meta-World's own held-out set, drawn by another generator than the training ones, so no demonstration
  used them, with reset seeds from EVAL_SEEDS['test'] on, which no demonstration drew;
- evaluation, block 2 (split 'test2'): the 50 test configurations of `metaworld.ML1(task, seed=1)`, another
  draw of the same held-out sets, none of them a training or a block-1 configuration, resets from
  EVAL_SEEDS['test2'] on.
ML1 hides the goal from its test observations; here it stays in the state, as in the demonstrations. Unseen
is not far: the nearest training configuration of a block-1 one (`unseen_margin`, the smallest over the 50)
lies 23 mm off for reach and pick-place, 11 mm for push, 0.8 mm for button-press, and 0.02 mm for
drawer-open, whose configuration is one number (the drawer's x); of a block-2 one 16 / 4.8 / 16 / 1.4 /
0.05 mm.

One rollout for every policy (sample.py's `metaworld_rollout`, `metaworld_evaluate`): this project's
checkpoints and LeRobot's (ACT, Diffusion Policy, tbd_vla) run the same episodes through the same calls;
`python -m data.metaworld --build=FILE` records the demonstrations, `python sample.py metaworld --ckpt=...`
evaluates (data/metaworld_benchmark.sh runs the side-by-side table).

Needs the extras (requirements-metaworld.txt: metaworld, mujoco) and the system's OSMesa for rendering on a
CPU: `bash data/metaworld_setup.sh VENV` installs both. Rendering follows the measured cheap settings: a
mujoco.Renderer without shadows, reflections, skybox or multisampling (about 12-15 ms a 64 x 64 frame,
against 150-210 ms for env.render()), the `corner` views turned upright.
"""
import os
import pickle
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")      # software OpenGL: no GPU, no display

TASKS = {                                          # task -> the instruction, as a person would say it
    "reach-v3": "move the gripper to the goal",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and put it on the goal",
    "drawer-open-v3": "open the drawer",
    "button-press-topdown-v3": "press the button down from above",
}
CAMERA = "corner"
CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
IMAGE_SIZE = 64
MAX_STEPS = 500                                    # Meta-World's own cap
EVAL_SEEDS = {"test": 1_000_000, "test2": 2_000_000}   # evaluation resets, block by block (demos: 0..)
EVAL_SEED = EVAL_SEEDS["test"]
SPLITS = {"train": ("MT1", 0), "test": ("ML1", 0), "test2": ("ML1", 1)}   # split -> (benchmark, its seed)


def available():
    """(True, '') when metaworld and mujoco import and render here, else (False, why)."""
    try:
        import metaworld  # noqa: F401
        import mujoco  # noqa: F401
    except ImportError as e:
        return False, f"Meta-World is not installed ({e}); bash data/metaworld_setup.sh VENV installs it"
    return True, ""


def configurations(task, split):
    """The task's 50 configurations (metaworld Task objects), goal observable: split 'train' (MT1's, the
    demonstrations'), 'test' or 'test2' (the held-out ones of ML1 at seed 0 or 1: evaluation's blocks)."""
    import metaworld
    from metaworld.types import Task
    if task not in TASKS:
        raise ValueError(f"task {task!r} is not one of {list(TASKS)}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    benchmark, seed = SPLITS[split]
    if benchmark == "MT1":
        tasks = metaworld.MT1(task, seed=seed).train_tasks
    else:
        tasks = metaworld.ML1(task, seed=seed).test_tasks
    out = []
    for t in tasks:
        data = dict(pickle.loads(t.data), partially_observable=False)        # the goal stays in the state
        out.append(Task(env_name=t.env_name, data=pickle.dumps(data)))
    return out


def rand_vecs(task, split):
    return np.stack([pickle.loads(t.data)["rand_vec"] for t in configurations(task, split)])


def unseen_margin(task, split="test", other="train"):
    """The smallest distance between a configuration of `split` and one of `other` (goal and object
    positions)."""
    mine = rand_vecs(task, split)
    theirs = rand_vecs(task, other)
    return float(np.linalg.norm(mine[:, None] - theirs[None], axis=-1).min())


class MetaWorld:
    """One Meta-World task as a gymnasium-style world with LeRobot keys. reset(seed) picks configuration
    seed % 50 of the split and seeds the reset with it; the episode ends at the first success (the expert's
    rule) or after max_steps."""

    def __init__(self, task, split="test", image_size=IMAGE_SIZE, camera=CAMERA, max_steps=MAX_STEPS):
        import mujoco
        from metaworld.policies import ENV_POLICY_MAP
        if camera not in CAMERAS:
            raise ValueError(f"camera={camera!r} is not one of Meta-World's cameras {CAMERAS}")
        self.task = task
        self.split = split
        self.camera = camera
        self.max_steps = max_steps
        self.configs = configurations(task, split)
        self.policy = ENV_POLICY_MAP[task]()
        self.env = pickle.loads(self.configs[0].data)["env_cls"]()     # the task's class, MT1's
        self.env.max_path_length = max_steps
        self.env.model.vis.quality.offsamples = 0            # no multisampling: most of a frame's cost
        self.renderer = mujoco.Renderer(self.env.model, image_size, image_size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = 0
        self.obs = None
        self.t = 0

    def close(self):
        self.renderer.close()
        self.env.close()

    def render(self):
        """uint8 [S, S, 3], upright (the corner views come out turned by 180 degrees)."""
        self.renderer.update_scene(self.env.data, camera=self.camera)
        image = self.renderer.render()
        return np.ascontiguousarray(image[::-1, ::-1]) if self.camera.startswith("corner") else image

    def observation(self):
        return {"observation.image": self.render(), "observation.state": self.obs.astype(np.float32),
                "task": TASKS[self.task]}

    def reset(self, seed):
        self.env.set_task(self.configs[seed % len(self.configs)])
        self.obs, _ = self.env.reset(seed=int(seed))
        self.t = 0
        return self.observation()

    def expert(self):
        """The scripted expert's action for the current state, clipped to the action space [-1, 1]."""
        return np.clip(self.policy.get_action(self.obs), -1, 1).astype(np.float32)

    def step(self, action):
        if self.obs is None:
            raise RuntimeError("call reset(seed) before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite values, got {a.tolist()}")
        self.obs, reward, _, _, info = self.env.step(np.clip(a, -1, 1))
        self.t += 1
        success = bool(info["success"])
        truncated = not success and self.t >= self.max_steps
        return self.observation(), float(success), success, truncated, {"is_success": success}


def build_metaworld(path, episodes_per_task=100, tasks=tuple(TASKS), image_size=IMAGE_SIZE, camera=CAMERA,
                    log=print):
    """The experts' demonstrations on the training configurations, one .npz (data/episodes.py's format):
    episode e of a task on configuration e % 50, reset seed e; every episode is kept and must succeed."""
    from data.episodes import write_episodes
    cols = {k: [] for k in ("observation.image", "observation.state", "action", "task", "episode_index",
                            "frame_index")}
    e = 0
    for task in tasks:
        world = MetaWorld(task, "train", image_size, camera)
        lengths = []
        for i in range(episodes_per_task):
            obs = world.reset(i)
            for t in range(world.max_steps):
                a = world.expert()
                for k, v in (("observation.image", obs["observation.image"]),
                             ("observation.state", obs["observation.state"]), ("action", a),
                             ("task", obs["task"]), ("episode_index", e), ("frame_index", t)):
                    cols[k].append(v)
                obs, _, done, truncated, info = world.step(a)
                if done or truncated:
                    break
            if not info["is_success"]:
                raise RuntimeError(f"the {task} expert failed on configuration {i % 50} (seed {i})")
            lengths.append(t + 1)
            e += 1
        world.close()
        log(f"{task}: {episodes_per_task} demonstrations, mean length {np.mean(lengths):.1f} steps")
    frames = {k: np.stack(v) if k != "task" else v for k, v in cols.items()}
    frames["episode_index"] = frames["episode_index"].astype(np.int64)
    frames["frame_index"] = frames["frame_index"].astype(np.int64)
    frames["world"] = np.asarray("metaworld")
    frames["camera"] = np.asarray(camera)          # train.py's checkpoint carries it to the evaluation
    write_episodes(path, frames)
    return path


EVAL_EPISODES = 50                                 # per task: each of the 50 test configurations once


def main(argv=None):
    """python -m data.metaworld --build=FILE [--episodes_per_task=100 --tasks=... --image_size=64
    --camera=corner]: the experts' demonstrations (evaluation: python sample.py metaworld --ckpt=...)."""
    import argparse
    p = argparse.ArgumentParser(prog="python -m data.metaworld", description=USAGE,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--build", required=True, help="the .npz file to write")
    p.add_argument("--episodes_per_task", type=int, default=100)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--image_size", type=int, default=IMAGE_SIZE)
    p.add_argument("--camera", default=CAMERA, choices=CAMERAS)
    args = p.parse_args(argv)
    t0 = time.time()
    build_metaworld(args.build, args.episodes_per_task, tuple(args.tasks.split(",")), args.image_size,
                    args.camera)
    print(f"wrote {args.build} in {time.time() - t0:.0f}s")


USAGE = """Record the experts' demonstrations of the five tasks (100 each by default) into one .npz file.

    python -m data.metaworld --build=runs/metaworld/demos.npz
    python -m data.metaworld --build=FILE --camera=topview --image_size=32    # another view or size
Evaluate a policy on the unseen configurations with `python sample.py metaworld --ckpt=... | --lerobot=...`.
"""

if __name__ == "__main__":
    main()
