"""Reach2D: a toy 2D world where an instruction names one of several coloured targets.

Pure numpy. No physics engine: the agent's position integrates the commanded displacement, which the
world clips to a bounded speed. Everything an episode does follows from its seed.

- arena: the square [-1, 1]^2; the image is IMG x IMG RGB, uint8
- state (D_s = 4): the agent's position and velocity (velocity = the last displacement)
- action (D_a = 2): a displacement per step, clipped to speed VMAX
- targets: 3 discs of distinct colours; the instruction names one, the others are distractors
- success: at rest (speed < V_STOP) inside the named target for HOLD steps in a row
- failure: touching a distractor, or MAX_STEPS without success

The expert is a state-feedback controller, so a policy that re-plans from what it sees can imitate it:
its next action depends only on (position, velocity, goal). It accelerates with bounded acceleration,
cruises at VMAX and brakes so that it stops on the target, so an action chunk has temporal structure.
"""
import numpy as np

from data import augment, detour
from data.world import (  # noqa: F401  (the shared part, re-exported: R.IMG, R.render, ...)
    AGENT_RGB, AMAX, BACKGROUND, COLOUR_NAMES, COLOURS, HOLD, IMG, MAX_STEPS, N_TARGETS, PHRASES, R_AGENT,
    R_TARGET, TRAIN_SEED_MIN, V_STOP, VMAX, camera, camera_zoom, clip_speed, expert_action, render,
    sample_scene, seg_dist)

# instruction words: the scenes' phrases, the training-time phrasings (data/augment.py) and the colours
PHRASE_WORDS = {w for p in PHRASES for w in p.format("").split()}
VOCAB = tuple(sorted(PHRASE_WORDS | set(augment.WORDS) | set(COLOUR_NAMES)))
WORLDS = ("reach2d", "detour")
# the model options this world trains with: its words, and the optional grounding part of the prompt
# (agent_query: the offset to the goal is taken from where the image shows the agent, not from the state)
MODEL_OPTIONS = dict(words=VOCAB, ground_colours=COLOUR_NAMES, goal_query=True, goal_offset=True,
                     agent_query=True)
# the detour world also asks "where is the obstacle?" (and states its offset from the agent), uses a wider and
# deeper model, decodes each token's most likely bin, one token per step, and executes half a block (H_a = 2)
# before it re-plans: there each beats the Reach2D choice (docs/results.md, the detour world; "Every training
# seed" for H_a = 2, which lifts the worst seeds; on Reach2D H_a = 4 gains nothing clean and loses background
# robustness, docs/results.md, "One block per chunk")
WORLD_OPTIONS = {"reach2d": MODEL_OPTIONS,
                 "detour": dict(MODEL_OPTIONS, obstacle_query=True, d_model=96, n_layer=4,
                                decoding="argmax", n_d=8,
                                H_a=2)}


class Reach2D:
    """The world as a gymnasium-style environment with LeRobot observation keys.

    `perturb` (a data.perturb.Perturbation) changes the world at evaluation time only: the scene, the
    start, the instruction, the camera and background of the renderer, or the policy's image.
    `world="detour"` puts an obstacle on the way, with two ways around it (data/detour.py); start_offset > 0
    moves its start that far off the symmetric line, to the coin's side, where the expert's way is unique."""

    def __init__(self, max_steps=None, perturb=None, world="reach2d", start_offset=0.0):
        if world not in WORLDS:
            raise ValueError(f"world={world!r} is not one of {WORLDS}")
        if world != "reach2d" and perturb is not None:
            raise ValueError("the perturbation suite runs on the default world only")
        if start_offset and world != "detour":
            raise ValueError("start_offset moves the start off the detour world's symmetric line; world must "
                             "be 'detour'")
        self.world, self.perturb, self.scene, self.start_offset = world, perturb, None, start_offset
        self.max_steps = max_steps or (detour.MAX_STEPS if world == "detour" else MAX_STEPS)

    def reset(self, seed):
        p = self.perturb
        if self.world == "detour":
            self.scene = s = detour.sample_scene(seed)
            if self.start_offset:
                _, normal = detour.geometry(s["obstacle"], s["targets"][s["goal"]])
                self.scene = dict(s,
                                  start=np.clip(s["start"] + s["coin"] * self.start_offset * normal, -1, 1))
        else:
            self.scene = sample_scene(seed) if p is None else p.scene(seed)
        self.seed = seed
        self.pos = self.scene["start"].copy()
        self.vel = np.zeros(2)
        self.t, self.rest = 0, 0
        self.done = False
        return self._obs()

    def _obs(self):
        s = self.scene
        p = self.perturb
        background, view = (BACKGROUND, None) if p is None else (p.background(), p.view())
        obstacle = s["obstacle"][None] if "obstacle" in s else None
        image = render(self.pos[None], s["targets"][None], [s["colours"]], background, view, obstacle)[0]
        if p is not None:
            image = p.image(image, self.seed * 1000 + self.t)
        state = np.concatenate([self.pos, self.vel]).astype(np.float32)
        return {"observation.image": image, "observation.state": state, "task": s["task"]}

    @property
    def goal(self):
        return self.scene["targets"][self.scene["goal"]]

    def expert(self):
        if "obstacle" in self.scene:
            return detour.detour_action(self.pos, self.vel, self.goal, self.scene["obstacle"],
                                        self.scene["coin"])
        return expert_action(self.pos, self.vel, self.goal)

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("call reset(seed) before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        a = clip_speed(a)
        prev, self.pos = self.pos, np.clip(self.pos + a, -1.0, 1.0)
        self.vel = a
        self.t += 1
        d = np.linalg.norm(self.scene["targets"] - self.pos, axis=-1)
        touched = any(d[j] < R_TARGET for j in range(len(d)) if j != self.scene["goal"])
        hit = False
        # the whole step, so no step jumps across it
        if "obstacle" in self.scene:
            hit = bool(seg_dist(self.scene["obstacle"], prev, self.pos) < detour.R_OBS)
            touched = touched or hit
        at_rest = d[self.scene["goal"]] < R_TARGET and np.linalg.norm(self.vel) < V_STOP
        self.rest = self.rest + 1 if at_rest else 0
        success = self.rest >= HOLD and not touched
        terminated = success or touched
        truncated = not terminated and self.t >= self.max_steps
        info = {"is_success": bool(success), "touched_distractor": bool(touched and not hit),
                "hit_obstacle": hit}
        return self._obs(), float(success), bool(terminated), bool(truncated), info


def grounding_labels(targets, colours):
    """Per palette colour: (x, y) of that colour's target and whether it is present. [N, C, 2], [N, C]."""
    n = len(colours)
    xy = np.zeros((n, len(COLOUR_NAMES), 2), np.float32)
    present = np.zeros((n, len(COLOUR_NAMES)), bool)
    for i in range(n):
        for j, c in enumerate(colours[i]):
            k = COLOUR_NAMES.index(c)
            xy[i, k], present[i, k] = targets[i][j], True
    return xy, present


def training_batch(rng, n, horizon, noise_frac=0.6, noise_std=0.02, random_vel_frac=0.3, rest_steps=4,
                   prefix_frac=0.0, prefix_max=8, prefix_noise=0.0, world="reach2d", labels="clean",
                   augment_frac=0.0, rephrase_frac=0.0, filler_frac=0.0):
    """`n` fresh training samples from training seeds: one random frame of one rollout per scene.

    Each concern is one function below, called in this order (the order of the random draws):
    training_scenes (which scenes), rollout_to_frame (noise_frac, noise_std, rest_steps: where in the
    rollout), random_velocity (random_vel_frac), training_images (augment_frac: camera, background,
    sensor), the instructions (rephrase_frac, filler_frac: data/augment.py), prefix_plans (prefix_frac,
    prefix_max, prefix_noise: training-time real-time chunking) and expert_labels (labels).
    Returns numpy arrays under LeRobot's keys (the model's batch, before torch): observation.image
    [n, IMG, IMG, 3] uint8, observation.state [n, 4], action [n, horizon, 2], task (the instructions),
    action.prefix_steps [n], and the grounding answers as the image shows them (in the camera's
    coordinates; the world's without a view): ground.xy [n, C, 2] per palette colour, ground.present
    [n, C], ground.goal [n, 2] for the named target, ground.agent [n, 2] for the agent (and, on the detour
    world, ground.obstacle [n, 2]); goal [n, 2] is the named target in the world (for analyses).
    world="detour": detour scenes, each rolled out and labelled by the expert on its own scene's side
    (data/detour.py).
    """
    if labels not in ("clean", "recorded"):
        raise ValueError(f"labels={labels!r} is not 'clean' or 'recorded'")
    scenes, obstacles, expert, dist = training_scenes(rng, n, world)
    goal = np.stack([s["targets"][s["goal"]] for s in scenes])
    pos, vel, noisy = rollout_to_frame(rng, scenes, goal, dist, expert, noise_frac, noise_std, rest_steps)
    vel = random_velocity(rng, vel, random_vel_frac)
    targets = np.stack([s["targets"] for s in scenes])
    colours = [s["colours"] for s in scenes]
    image, view = training_images(rng, pos, targets, colours, obstacles, augment_frac)
    tasks = [s["task"] for s in scenes]
    if rephrase_frac > 0 or filler_frac > 0:
        tasks = augment.rephrase(tasks, [s["colours"][s["goal"]] for s in scenes], rng, rephrase_frac,
                                 filler_frac)
    prefix, offset, jitter = prefix_plans(rng, n, prefix_frac, prefix_max, prefix_noise)
    actions = expert_labels(rng, pos, vel, goal, expert, horizon, prefix, offset, jitter,
                            labels == "recorded", noisy, noise_std)
    state = np.concatenate([pos, vel], axis=-1)
    out = {"observation.image": image, "observation.state": state.astype(np.float32),
           "action": actions.astype(np.float32), "task": tasks, "action.prefix_steps": prefix,
           "goal": goal.astype(np.float32)}
    return {**out, **grounding_answers(targets, colours, goal, pos, obstacles, view)}


def training_scenes(rng, n, world):
    """`n` scenes from training seeds, their obstacles (None on Reach2D), the world's expert
    (position, velocity, goal) -> action, and each scene's path length from its start to its goal."""
    if world not in WORLDS:
        raise ValueError(f"world={world!r} is not one of {WORLDS}")
    seeds = rng.integers(TRAIN_SEED_MIN, 2**31 - 1, size=n)
    if world == "detour":
        scenes = detour.sample_scenes(seeds)
        obstacles = np.stack([s["obstacle"] for s in scenes])
        coins = np.array([s["coin"] for s in scenes])
        expert = lambda p, v, g: detour.detour_action(p, v, g, obstacles, coins)
        return scenes, obstacles, expert, detour.path_length(scenes)
    scenes = [sample_scene(int(s)) for s in seeds]
    dist = np.linalg.norm(np.stack([s["targets"][s["goal"]] - s["start"] for s in scenes]), axis=-1)
    return scenes, None, expert_action, dist


def rollout_to_frame(rng, scenes, goal, dist, expert, noise_frac, noise_std, rest_steps):
    """Each scene rolled out to a random frame: (position [n, 2], velocity [n, 2], noisy [n, 1]).

    The frame's time is uniform over the scene's approach time plus `rest_steps`, so frames of an agent
    already parked on the target stay rare (a fixed window of 40 steps made half the frames "at rest",
    and the policy learned to stand still). A share `noise_frac` of the rollouts (`noisy`) are driven by
    the expert plus Gaussian action noise, so the policy sees states off the expert's path."""
    n = len(scenes)
    pos = np.stack([s["start"] for s in scenes])
    vel = np.zeros_like(pos)
    t_frame = np.floor(rng.random(n) * (np.ceil(dist / VMAX + VMAX / AMAX) + rest_steps)).astype(int)
    noisy = (rng.random(n) < noise_frac)[:, None]
    for t in range(int(t_frame.max(initial=0))):
        live = (t < t_frame)[:, None]
        a = clip_speed(expert(pos, vel, goal) + noisy * rng.normal(0, noise_std, size=pos.shape))
        pos = np.where(live, np.clip(pos + a, -1, 1), pos)
        vel = np.where(live, a, vel)
    return pos, vel, noisy


def random_velocity(rng, vel, random_vel_frac):
    """In a share `random_vel_frac` of the frames the velocity is replaced by a random one, so that the
    velocity alone never tells the next action (without it the policy learned to continue its own
    velocity: the copycat shortcut of behaviour cloning)."""
    n = len(vel)
    swap = rng.random(n) < random_vel_frac
    angle = rng.uniform(0, 2 * np.pi, n)
    speed = VMAX * np.sqrt(rng.random(n))
    return np.where(swap[:, None], np.stack([np.cos(angle), np.sin(angle)], -1) * speed[:, None], vel)


def training_images(rng, pos, targets, colours, obstacles, augment_frac):
    """The frames' images, a share `augment_frac` seen through a random camera, background and sensor
    (data/augment.py), and the view (None without augmentation) the grounding answers are drawn in."""
    n = len(pos)
    if augment_frac <= 0:                       # no extra draws: the stream stays as it was without it
        return render(pos, targets, colours, BACKGROUND, None, obstacles), None
    aug = rng.random(n) < augment_frac
    angle, shift, zoom = augment.random_views(rng, n)
    view = (np.where(aug, angle, 0.0), np.where(aug[:, None], shift, 0.0), np.where(aug, zoom, 1.0))
    background = np.where(aug[:, None], augment.random_backgrounds(rng, n, BACKGROUND), BACKGROUND)
    image = render(pos, targets, colours, background, view, obstacles)
    if aug.any():
        image[aug] = augment.random_sensor(image[aug], rng)
    return image, view


def prefix_plans(rng, n, prefix_frac, prefix_max, prefix_noise):
    """Training-time real-time chunking: (prefix_steps [n], offset [n, 2], jitter [n, 1]).

    In a share `prefix_frac` of the samples the first d ~ U{1..prefix_max} timesteps of the chunk are a
    given prefix (prefix_steps = d; 0 elsewhere), as the frozen, already executed actions are at
    inference. With prefix_noise = 0 the prefix is the expert's own; with prefix_noise > 0 it comes from a
    perturbed expert (a constant offset and per-step noise, each with a standard deviation drawn from
    U(0, prefix_noise)), as an older, imperfect plan would be; offset and jitter are None without noise."""
    noise = (np.zeros((n, 2)), np.zeros((n, 1))) if prefix_noise > 0 else (None, None)
    if prefix_frac <= 0:                        # no extra draws: the default stream stays as it was
        return (np.zeros(n, np.int64), *noise)
    prefix = np.where(rng.random(n) < prefix_frac, rng.integers(1, prefix_max + 1, n), 0)
    offset = rng.normal(size=(n, 2)) * rng.uniform(0, prefix_noise, (n, 1))
    jitter = rng.uniform(0, prefix_noise, (n, 1))
    if prefix_noise <= 0:
        return prefix, None, None
    return prefix, offset, jitter


def expert_labels(rng, pos, vel, goal, expert, horizon, prefix, offset, jitter, recorded, noisy, noise_std):
    """The next `horizon` actions [n, horizon, 2]: the clean expert's from the frame's state, after any
    perturbed prefix (the labels after it are the expert's correction from wherever the prefix left the
    agent). recorded=True labels a noisy rollout's frame as a recording would: the expert's action at each
    of the next states the rollout itself (noise included) goes through."""
    actions = []
    p = pos.copy()
    v = vel.copy()
    for t in range(horizon):
        a = expert(p, v, goal)
        if offset is not None:
            a = a + (t < prefix)[:, None] * (offset + jitter * rng.normal(size=(len(p), 2)))
        a = clip_speed(a)
        actions.append(a)
        if recorded:                            # the rollout goes on with its noise; the label stays clean
            a = clip_speed(a + noisy * rng.normal(0, noise_std, size=a.shape))
        p = np.clip(p + a, -1, 1)
        v = a
    return np.stack(actions, 1)                 # [horizon][n, 2] -> [n, horizon, 2]


def grounding_answers(targets, colours, goal, pos, obstacles, view):
    """The grounding part's answers as the image shows them (through `view`; the world's without one)."""
    n = len(pos)
    xy, present = grounding_labels(targets, colours)
    drawn = lambda p: np.clip(p if view is None else camera(view, n)(p), -1, 1).astype(np.float32)
    out = {"ground.xy": np.where(present[..., None], drawn(xy), 0.0).astype(np.float32),
           "ground.present": present, "ground.goal": drawn(goal), "ground.agent": drawn(pos)}
    if obstacles is not None:
        out["ground.obstacle"] = drawn(obstacles)
    return out
