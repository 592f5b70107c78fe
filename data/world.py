"""What the two toy worlds share (data/reach2d.py, data/detour.py): the arena's constants, a Reach2D scene,
the expert's bounded-acceleration controller, the speed limit and the renderer. Pure numpy.

- arena: the square [-1, 1]^2; the image is IMG x IMG RGB, uint8
- state (D_s = 4): the agent's position and velocity (velocity = the last displacement)
- action (D_a = 2): a displacement per step, clipped to speed VMAX
"""
import itertools
import math

import numpy as np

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
R_OBS = 0.16                  # the detour world's obstacle: its radius and colour (render draws it)
OBS_RGB = (150, 150, 150)


def seg_dist(p, a, b):
    """Distance from points p to the segments a-b, all [..., 2] -> [...]."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def sample_scene(seed, n_targets=N_TARGETS, min_sep=0.45):
    """A scene from its seed: start, target positions and colours, the goal index and the instruction.

    Rejection sampling keeps targets apart and keeps the straight path to the goal clear of distractors,
    so the expert succeeds on every seed. The checks run on Python floats (the arrays are 3 x 2: numpy's
    per-call cost was a quarter of a training batch); each is the same arithmetic as seg_dist and
    np.linalg.norm, in the same order, so a seed gives the same scene to the last bit.
    """
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        targets = rng.uniform(-0.8, 0.8, size=(n_targets, 2))
        t = targets.tolist()
        if any(_dist(p, q) < min_sep for p, q in itertools.combinations(t, 2)):
            continue
        start = rng.uniform(-0.9, 0.9, size=2)
        s = start.tolist()
        if min(_dist(p, s) for p in t) < 0.4:
            continue
        goal = int(rng.integers(n_targets))
        if not all(_seg_dist(t[j], s, t[goal]) > R_TARGET + 0.13 for j in range(n_targets) if j != goal):
            continue
        colours = [COLOUR_NAMES[i] for i in rng.permutation(len(COLOUR_NAMES))[:n_targets]]
        task = PHRASES[int(rng.integers(len(PHRASES)))].format(colours[goal])
        return dict(start=start, targets=targets, colours=colours, goal=goal, task=task)
    raise RuntimeError(f"could not place a scene for seed {seed}")


def _dist(p, q):
    """np.linalg.norm(p - q) for two points given as [x, y] lists."""
    dx, dy = p[0] - q[0], p[1] - q[1]
    return math.sqrt(dx * dx + dy * dy)


def _seg_dist(p, a, b):
    """seg_dist for one point and one segment given as [x, y] lists."""
    abx, aby = b[0] - a[0], b[1] - a[1]
    t = ((p[0] - a[0]) * abx + (p[1] - a[1]) * aby) / max(abx * abx + aby * aby, 1e-12)
    t = min(max(t, 0.0), 1.0)
    return _dist(p, (a[0] + t * abx, a[1] + t * aby))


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
    # pixel centres in arena units
    px = ((np.arange(IMG) + 0.5) / IMG * 2 - 1).astype(np.float32)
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
        disc(np.asarray(obstacles, np.float32), R_OBS * zoom, np.tile(np.array(OBS_RGB, np.float32), (n, 1)))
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
    # [N, 2, 2]
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2) * camera_zoom(view, n)[:, None, None]
    return lambda p: np.einsum("nij,n...j->n...i", rot, p) + shift.reshape((n,) + (1,) * (p.ndim - 2) + (2,))
