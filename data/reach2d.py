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

from data import augment

IMG = 32                      # image side in pixels
VMAX = 0.12                   # max speed (arena units per step)
AMAX = 0.03                   # expert's max change of velocity per step
R_TARGET = 0.12               # target disc radius
R_AGENT = 0.06                # agent disc radius (drawing only; the agent is a point)
V_STOP = 0.01                 # "at rest" speed
HOLD = 3                      # steps at rest inside the target to succeed
MAX_STEPS = 60                # episode step limit
N_TARGETS = 3
COLOURS = {"red": (230, 40, 40), "green": (40, 200, 60), "blue": (50, 90, 240), "yellow": (235, 215, 40)}
COLOUR_NAMES = tuple(COLOURS)
PHRASES = ("reach the {} target", "go to the {} target", "move to the {} one", "touch the {} dot")
BACKGROUND = (30, 30, 34)
AGENT_RGB = (245, 245, 245)
TRAIN_SEED_MIN = 1_000_000    # training scenes use seeds >= this; evaluation uses seeds 0, 1, 2, ...
# instruction words: the scenes' phrases, the training-time phrasings (data/augment.py) and the colours
VOCAB = tuple(sorted({w for p in PHRASES for w in p.format("").split()} | set(augment.WORDS) | set(COLOUR_NAMES)))
WORLDS = ("reach2d", "detour")
# the model options this world trains with: its words, and the optional grounding part of the prompt
# (agent_query: the offset to the goal is taken from where the image shows the agent, not from the state)
MODEL_OPTIONS = dict(words=VOCAB, ground_colours=COLOUR_NAMES, goal_query=True, goal_offset=True, agent_query=True)
# the detour world also asks "where is the obstacle?" (and states its offset from the agent), uses a wider and
# deeper model, and decodes each token's most likely bin, one token per step: there each beats the Reach2D
# choice (README: The detour world)
WORLD_OPTIONS = {"reach2d": MODEL_OPTIONS,
                 "detour": dict(MODEL_OPTIONS, obstacle_query=True, d_model=96, n_layer=4, decoding="argmax", n_d=8)}


def _seg_dist(p, a, b):
    """Distance from points p to the segments a-b, all [..., 2] -> [...]."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def sample_scene(seed, n_targets=N_TARGETS, min_sep=0.45):
    """A scene from its seed: start, target positions and colours, the goal index and the instruction.

    Rejection sampling keeps targets apart and keeps the straight path to the goal clear of distractors,
    so the expert succeeds on every seed.
    """
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        targets = rng.uniform(-0.8, 0.8, size=(n_targets, 2))
        d = np.linalg.norm(targets[:, None] - targets[None], axis=-1) + np.eye(n_targets) * 9
        if d.min() < min_sep:
            continue
        start = rng.uniform(-0.9, 0.9, size=2)
        if np.linalg.norm(targets - start, axis=-1).min() < 0.4:
            continue
        goal = int(rng.integers(n_targets))
        clear = all(_seg_dist(targets[j], start, targets[goal]) > R_TARGET + 0.13
                    for j in range(n_targets) if j != goal)
        if not clear:
            continue
        colours = [COLOUR_NAMES[i] for i in rng.permutation(len(COLOUR_NAMES))[:n_targets]]
        task = PHRASES[int(rng.integers(len(PHRASES)))].format(colours[goal])
        return dict(start=start, targets=targets, colours=colours, goal=goal, task=task)
    raise RuntimeError(f"could not place a scene for seed {seed}")


def expert_action(pos, vel, goal):
    """Expert displacement for arrays of shape [..., 2]: accelerate, cruise, brake to a stop, with bounded
    acceleration AMAX. The speed cap is the discrete-time braking curve: from speed v, braking by AMAX per
    step covers about v * (v / AMAX + 1) / 2, so v is the largest speed that still stops within the
    remaining distance (the continuous sqrt(2 * AMAX * dist) brakes too late and overshoots)."""
    delta = goal - pos
    dist = np.linalg.norm(delta, axis=-1, keepdims=True)
    brake = AMAX * (np.sqrt(0.25 + 2 * dist / AMAX) - 0.5)
    speed = np.minimum(np.minimum(VMAX, brake), dist)                 # never past the goal in one step
    desired = delta / np.maximum(dist, 1e-9) * speed
    dv = desired - vel
    dv_norm = np.linalg.norm(dv, axis=-1, keepdims=True)
    return vel + dv * np.minimum(1.0, AMAX / np.maximum(dv_norm, 1e-9))


def clip_speed(action):
    n = np.linalg.norm(action, axis=-1, keepdims=True)
    return action * np.minimum(1.0, VMAX / np.maximum(n, 1e-12))


def render(pos, targets, colours, background=BACKGROUND, view=None, obstacles=None):
    """Images [N, IMG, IMG, 3] uint8 for agent positions [N, 2], targets [N, T, 2], colours [N][T], and the
    detour world's grey obstacles [N, 2] (None: no obstacle). background: RGB [3] or one per image [N, 3];
    view: the camera (angle, shift [2], zoom), each one value or one per image ([N], [N, 2], [N]).

    Discs have a one-pixel soft edge, so positions are visible to sub-pixel precision.
    """
    pos, targets = np.asarray(pos, np.float32), np.asarray(targets, np.float32)
    n = pos.shape[0]
    px = ((np.arange(IMG) + 0.5) / IMG * 2 - 1).astype(np.float32)                     # pixel centres in arena units
    gx, gy = np.meshgrid(px, -px)                                  # image row 0 is the top (y = +1)
    img = np.empty((n, IMG, IMG, 3), np.float32)
    img[:] = np.asarray(background, np.float32).reshape(-1, 1, 1, 3)
    scale = IMG / 2                                                # pixels per arena unit
    zoom = np.ones(n, np.float32)
    if view is not None:                       # a camera change: rotate by angle, zoom, then shift the scene
        move = camera(view, n)
        pos, targets, zoom = move(pos), move(targets), camera_zoom(view, n)
        obstacles = None if obstacles is None else move(np.asarray(obstacles, np.float32))

    def disc(centre, radius, rgb):                                 # centre [N, 2], radius [N], rgb [N, 3]
        d = np.sqrt((gx[None] - centre[:, 0, None, None]) ** 2 + (gy[None] - centre[:, 1, None, None]) ** 2)
        alpha = np.clip((radius[:, None, None] - d) * scale + 0.5, 0.0, 1.0)[..., None]   # [N, IMG, IMG, 1]
        img[:] = img * (1 - alpha) + alpha * rgb[:, None, None, :]

    if obstacles is not None:
        disc(np.asarray(obstacles, np.float32), detour.R_OBS * zoom, np.tile(np.array(detour.OBS_RGB, np.float32), (n, 1)))
    for j in range(targets.shape[1]):
        disc(targets[:, j], R_TARGET * zoom, np.array([COLOURS[c[j]] for c in colours], np.float32))
    disc(pos, R_AGENT * zoom, np.tile(np.array(AGENT_RGB, np.float32), (n, 1)))
    return np.round(img).astype(np.uint8)


def camera_zoom(view, n):
    return np.broadcast_to(np.asarray(view[2], np.float32), (n,))


def camera(view, n):
    """The map from arena to camera coordinates of a view (angle, shift, zoom): points [N, ..., 2] -> same."""
    angle = np.broadcast_to(np.asarray(view[0], np.float32), (n,))
    shift = np.broadcast_to(np.asarray(view[1], np.float32), (n, 2))
    c, s = np.cos(angle), np.sin(angle)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2) * camera_zoom(view, n)[:, None, None]  # [N, 2, 2]
    return lambda p: np.einsum("nij,n...j->n...i", rot, p) + shift.reshape((n,) + (1,) * (p.ndim - 2) + (2,))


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
            raise ValueError("start_offset moves the start off the detour world's symmetric line; world must be 'detour'")
        self.world, self.perturb, self.scene, self.start_offset = world, perturb, None, start_offset
        self.max_steps = max_steps or (detour.MAX_STEPS if world == "detour" else MAX_STEPS)

    def reset(self, seed):
        p = self.perturb
        if self.world == "detour":
            self.scene = s = detour.sample_scene(seed)
            if self.start_offset:
                _, normal = detour.geometry(s["obstacle"], s["targets"][s["goal"]])
                self.scene = dict(s, start=np.clip(s["start"] + s["coin"] * self.start_offset * normal, -1, 1))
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
            return detour.detour_action(self.pos, self.vel, self.goal, self.scene["obstacle"], self.scene["coin"])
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
        if "obstacle" in self.scene:                               # the whole step, so no step jumps across it
            hit = bool(_seg_dist(self.scene["obstacle"], prev, self.pos) < detour.R_OBS)
            touched = touched or hit
        at_rest = d[self.scene["goal"]] < R_TARGET and np.linalg.norm(self.vel) < V_STOP
        self.rest = self.rest + 1 if at_rest else 0
        success = self.rest >= HOLD and not touched
        terminated = success or touched
        truncated = not terminated and self.t >= self.max_steps
        info = {"is_success": bool(success), "touched_distractor": bool(touched and not hit), "hit_obstacle": hit}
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
                   prefix_frac=0.0, prefix_max=8, prefix_noise=0.0, world="reach2d", labels="clean", augment_frac=0.0,
                   rephrase_frac=0.0, filler_frac=0.0):
    """`n` fresh training samples from training seeds: one random frame of one rollout per scene.

    The frame's time is uniform over the scene's approach time plus `rest_steps`, so frames of an agent
    already parked on the target stay rare (a fixed window of 40 steps made half the frames "at rest",
    and the policy learned to stand still). A fraction `noise_frac` of the rollouts are driven by the expert plus Gaussian action noise, so the
    policy sees states off the expert's path; in a fraction `random_vel_frac` of the frames the velocity
    is replaced by a random one, so that the velocity alone never tells the next action (without it the
    policy learned to continue its own velocity: the copycat shortcut of behaviour cloning). The labels are always the clean expert's next `horizon`
    actions from the frame's state.

    Training-time real-time chunking: in a fraction `prefix_frac` of the samples the first d ~ U{1..prefix_max}
    timesteps of the chunk are a given prefix (`prefix_steps` = d; 0 elsewhere), as the frozen, already
    executed actions are at inference. With prefix_noise = 0 the prefix is the expert's own; with
    prefix_noise > 0 it comes from a perturbed expert (a constant offset and per-step noise, each with a
    standard deviation drawn from U(0, prefix_noise)), as an older, imperfect plan would be, and the
    labels after it are the expert's correction from wherever the prefix left the agent.
    labels="recorded" instead labels a noisy rollout's frame as a recording would: the expert's action at each
    of the next `horizon` states the rollout itself (noise included) goes through.
    augment_frac: the share of samples seen through a random camera, background and sensor; rephrase_frac and
    filler_frac: the shares of instructions re-drawn and given a made-up word (data/augment.py).
    Returns numpy arrays: image [n, IMG, IMG, 3] uint8, state [n, 4], action [n, horizon, 2], and the
    grounding answers as the image shows them (in the camera's coordinates; the world's without a view):
    ground_xy [n, C, 2] per palette colour, ground_present [n, C], ground_goal [n, 2] for the named target,
    ground_agent [n, 2] for the agent (and, on the detour world, ground_obstacle [n, 2]); goal [n, 2] is the
    named target in the world, task the instructions.
    world="detour": detour scenes, each rolled out and labelled by the expert
    on its own scene's side (data/detour.py).
    """
    if world not in WORLDS:
        raise ValueError(f"world={world!r} is not one of {WORLDS}")
    if labels not in ("clean", "recorded"):
        raise ValueError(f"labels={labels!r} is not 'clean' or 'recorded'")
    seeds = rng.integers(TRAIN_SEED_MIN, 2**31 - 1, size=n)
    if world == "detour":
        scenes = detour.sample_scenes(seeds)
        obstacles, coins = np.stack([s["obstacle"] for s in scenes]), np.array([s["coin"] for s in scenes])
        expert = lambda p, v, g: detour.detour_action(p, v, g, obstacles, coins)
        dist = detour.path_length(scenes)
    else:
        scenes, obstacles, expert = [sample_scene(int(s)) for s in seeds], None, expert_action
    pos = np.stack([s["start"] for s in scenes])
    goal = np.stack([s["targets"][s["goal"]] for s in scenes])
    vel = np.zeros_like(pos)
    if world != "detour":
        dist = np.linalg.norm(goal - pos, axis=-1)
    t_frame = np.floor(rng.random(n) * (np.ceil(dist / VMAX + VMAX / AMAX) + rest_steps)).astype(int)
    noisy = (rng.random(n) < noise_frac)[:, None]
    for t in range(int(t_frame.max(initial=0))):
        live = (t < t_frame)[:, None]
        a = expert(pos, vel, goal) + noisy * rng.normal(0, noise_std, size=pos.shape)
        a = clip_speed(a)
        pos = np.where(live, np.clip(pos + a, -1, 1), pos)
        vel = np.where(live, a, vel)
    swap = rng.random(n) < random_vel_frac
    angle, speed = rng.uniform(0, 2 * np.pi, n), VMAX * np.sqrt(rng.random(n))
    vel = np.where(swap[:, None], np.stack([np.cos(angle), np.sin(angle)], -1) * speed[:, None], vel)
    state = np.concatenate([pos, vel], axis=-1)
    targets = np.stack([s["targets"] for s in scenes])
    colours = [s["colours"] for s in scenes]
    aug = rng.random(n) < augment_frac if augment_frac > 0 else np.zeros(n, bool)
    view, background = None, BACKGROUND
    if augment_frac > 0:                             # no extra draws otherwise: the stream stays as it was
        angle, shift, zoom = augment.random_views(rng, n)
        view = (np.where(aug, angle, 0.0), np.where(aug[:, None], shift, 0.0), np.where(aug, zoom, 1.0))
        background = np.where(aug[:, None], augment.random_backgrounds(rng, n, BACKGROUND), BACKGROUND)
    image = render(pos, targets, colours, background, view, obstacles)
    if aug.any():
        image[aug] = augment.random_sensor(image[aug], rng)
    tasks = [s["task"] for s in scenes]
    if rephrase_frac > 0 or filler_frac > 0:
        tasks = augment.rephrase(tasks, [s["colours"][s["goal"]] for s in scenes], rng, rephrase_frac, filler_frac)
    prefix, offset, jitter = np.zeros(n, np.int64), np.zeros((n, 2)), np.zeros((n, 1))
    if prefix_frac > 0:                         # no extra draws otherwise: the default stream stays as it was
        prefix = np.where(rng.random(n) < prefix_frac, rng.integers(1, prefix_max + 1, n), 0)
        offset = rng.normal(size=(n, 2)) * rng.uniform(0, prefix_noise, (n, 1))
        jitter = rng.uniform(0, prefix_noise, (n, 1))
    actions, p, v = [], pos.copy(), vel.copy()
    for t in range(horizon):                    # the clean expert's next `horizon` actions (after any prefix)
        a = expert(p, v, goal)
        if prefix_noise > 0:
            a = a + (t < prefix)[:, None] * (offset + jitter * rng.normal(size=(n, 2)))
        a = clip_speed(a)
        actions.append(a)
        if labels == "recorded":                # the rollout goes on with its own noise; the label stays clean
            a = clip_speed(a + noisy * rng.normal(0, noise_std, size=a.shape))
        p, v = np.clip(p + a, -1, 1), a
    xy, present = grounding_labels(targets, colours)
    drawn = lambda p: np.clip(p if view is None else camera(view, n)(p), -1, 1).astype(np.float32)   # as the image shows
    return dict(image=image, state=state.astype(np.float32), action=np.stack(actions, 1).astype(np.float32),
                ground_xy=np.where(present[..., None], drawn(xy), 0.0).astype(np.float32), ground_present=present,
                ground_goal=drawn(goal), ground_agent=drawn(pos), goal=goal.astype(np.float32), task=tasks,
                prefix_steps=prefix, **({} if obstacles is None else {"ground_obstacle": drawn(obstacles)}))


from data import detour  # noqa: E402  (the detour world builds on this module, so it comes last)
