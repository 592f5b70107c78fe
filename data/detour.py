"""Detour: Reach2D with an obstacle on the way, and two equally good ways around it.

`Reach2D(world="detour")` and `training_batch(..., world="detour")` use it; the default world is unchanged.

- a grey disc (radius R_OBS) sits on the straight line from the start to the named target, about half way;
  touching it fails the episode, like touching a distractor
- the expert goes around it on the left or on the right. Near the symmetric line (the line through the
  obstacle's centre and the goal, on which the start lies) the side is the episode's coin flip, which
  nothing in the observation shows; outside a narrow band around that line it keeps to the side the agent
  is already on, so a policy that re-plans can imitate it
- demonstrations from the same first observation are therefore bimodal, and the mean of the two ways runs
  straight into the obstacle

Rejection sampling keeps a scene only if the expert succeeds on both sides, so it succeeds on every seed.
"""
import numpy as np

from data import world as W
from data.world import OBS_RGB, R_OBS  # noqa: F401  (the obstacle's look, drawn by world.render)

# The margins set how closely the expert shaves the obstacle: 0.14 / 0.05 left it 0.09 (1.4 pixels) at the
# closest, less than a trained policy's drift over the first chunk, so flank hits were most of its failures.
# 0.20 / 0.10 leave a median 0.15 (2.4 pixels, at least 0.11) at the same episode length (README: The detour
# world).
WAYPOINT = R_OBS + 0.20       # the expert heads for the point this far to the side of the obstacle's centre
CLEAR = 0.10                  # ... until the straight line to the goal passes the obstacle with this margin
BAND = 0.03                   # within this lateral distance of the symmetric line the coin picks the side
MAX_STEPS = 70                # a detour is longer than the straight way


def geometry(obstacle, goal):
    """The symmetric line's unit direction (from the obstacle to the goal) and its unit normal, [..., 2]."""
    axis = goal - obstacle
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
    return axis, np.stack([-axis[..., 1], axis[..., 0]], -1)


def side_of(pos, obstacle, goal, coin):
    """The side (+1 / -1 along the normal) the expert takes: the agent's own side, or the coin in the band."""
    _, normal = geometry(obstacle, goal)
    lateral = np.sum((pos - obstacle) * normal, -1)
    return np.where(np.abs(lateral) > BAND, np.sign(lateral), coin)


def blocked(pos, goal, obstacle):
    """Does the straight line from pos to the goal still pass within R_OBS + CLEAR of the obstacle? [...]"""
    return W.seg_dist(obstacle, pos, goal) < R_OBS + CLEAR


def detour_action(pos, vel, goal, obstacle, coin):
    """Expert displacement [..., 2]: while the straight line to the goal still passes within R_OBS + CLEAR of
    the obstacle, head (with Reach2D's bounded-acceleration controller) for the waypoint beside it on the
    chosen side; after that, for the goal."""
    _, normal = geometry(obstacle, goal)
    side = side_of(pos, obstacle, goal, coin)
    aim = np.where(blocked(pos, goal, obstacle)[..., None],
                   obstacle + side[..., None] * normal * WAYPOINT, goal)
    return W.expert_action(pos, vel, aim)


def simulate(scenes, coins, policy=None, max_steps=MAX_STEPS):
    """The world's rules without rendering, for M scenes at once: run the expert with coins [M] (or
    policy(pos [M, 2], vel [M, 2]) -> actions). Returns (positions [M, T+1, 2], each held after its episode
    ends, the outcomes: 'success', 'obstacle', 'distractor' or 'timeout', and the steps [M] they took)."""
    start = np.stack([s["start"] for s in scenes]).astype(np.float64)
    targets = np.stack([s["targets"] for s in scenes])
    gi, M = np.array([s["goal"] for s in scenes]), len(scenes)
    goal, obs, coins = targets[np.arange(M), gi], np.stack([s["obstacle"] for s in scenes]), np.asarray(coins)
    others = np.arange(targets.shape[1])[None] != gi[:, None]                   # [M, T] distractor mask
    pos, vel, rest, path = start, np.zeros_like(start), np.zeros(M, int), [start]
    outcome, steps = np.array(["timeout"] * M, dtype=object), np.full(M, max_steps)
    for t in range(max_steps):
        live = outcome == "timeout"
        steps[live] = t + 1
        if not live.any():
            break
        a = W.clip_speed(detour_action(pos, vel, goal, obs, coins) if policy is None else policy(pos, vel))
        new = np.clip(pos + a, -1, 1)
        outcome[live & (W.seg_dist(obs, pos, new) < R_OBS)] = "obstacle"
        pos, vel = np.where(live[:, None], new, pos), np.where(live[:, None], a, vel)
        path.append(pos)
        live = outcome == "timeout"
        d = np.linalg.norm(targets - pos[:, None], axis=-1)
        outcome[live & ((d < W.R_TARGET) & others).any(1)] = "distractor"
        at_rest = (d[np.arange(M), gi] < W.R_TARGET) & (np.linalg.norm(vel, axis=-1) < W.V_STOP)
        rest = np.where(at_rest, rest + 1, 0)
        outcome[(outcome == "timeout") & (rest >= W.HOLD)] = "success"
    return np.stack(path, 1), list(outcome), steps


def rollout(scene, coin, policy=None, max_steps=MAX_STEPS):
    """simulate for one scene: (positions [T+1, 2] up to the step the episode ended, outcome)."""
    path, (outcome,), (steps,) = simulate([scene], [coin], policy, max_steps)
    return path[0][:steps + 1], outcome


def expert_succeeds(scenes, coins, max_steps=MAX_STEPS - 10):
    """For M scenes and coins [M]: does the expert succeed?"""
    return np.array(simulate(scenes, coins, max_steps=max_steps)[1]) == "success"


def _candidate(rng, n_targets):
    """A Reach2D scene with an obstacle half way to the goal, or None if it fails the geometric checks."""
    s = W.sample_scene(int(rng.integers(2**31 - 1)), n_targets)
    start, goal = s["start"], s["targets"][s["goal"]]
    if np.linalg.norm(goal - start) < 0.9:
        return None
    obstacle = start + rng.uniform(0.45, 0.55) * (goal - start)
    if np.linalg.norm(s["targets"] - obstacle, axis=-1).min() < R_OBS + W.R_TARGET + 0.1:
        return None
    return dict(s, obstacle=obstacle, coin=float(rng.choice([-1.0, 1.0])))


def sample_scenes(seeds, n_targets=W.N_TARGETS):
    """sample_scene for many seeds at once, with the expert check vectorized: the same scenes, faster."""
    rngs = [np.random.default_rng(int(s)) for s in seeds]
    out = [None] * len(seeds)
    todo = list(range(len(seeds)))
    for _ in range(1000):
        cands = {}
        for i in todo:                                        # draw until the geometry passes (no expert yet)
            while cands.get(i) is None:
                cands[i] = _candidate(rngs[i], n_targets)
        pairs = [cands[i] for i in todo for _ in (0, 1)]
        ok = expert_succeeds(pairs, [-1.0, 1.0] * len(todo)).reshape(-1, 2).all(1)   # both sides must succeed
        for i, good in zip(todo, ok):
            if good:
                out[i] = cands[i]
        todo = [i for i in todo if out[i] is None]
        if not todo:
            return out
    raise RuntimeError(f"could not place detour scenes for seeds {[seeds[i] for i in todo]}")


def sample_scene(seed, n_targets=W.N_TARGETS):
    """A Reach2D scene plus `obstacle` [2] (on the start-goal segment, about half way) and `coin` (+1 / -1,
    the side the expert takes from the start). Kept only if the expert succeeds on both sides."""
    return sample_scenes([seed], n_targets)[0]


def path_length(scenes):
    """Length of the expert's way start -> waypoint -> goal, [N] (sets the frame times of training_batch)."""
    start = np.stack([s["start"] for s in scenes])
    goal = np.stack([s["targets"][s["goal"]] for s in scenes])
    obs = np.stack([s["obstacle"] for s in scenes])
    _, normal = geometry(obs, goal)
    w = obs + normal * WAYPOINT
    return np.linalg.norm(w - start, axis=-1) + np.linalg.norm(goal - w, axis=-1)
