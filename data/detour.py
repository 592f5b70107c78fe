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

from data import reach2d as R

R_OBS = 0.16                  # obstacle radius
OBS_RGB = (150, 150, 150)
WAYPOINT = R_OBS + 0.14       # the expert heads for the point this far to the side of the obstacle's centre
CLEAR = 0.05                  # ... until the straight line to the goal passes the obstacle with this margin
BAND = 0.03                   # within this lateral distance of the symmetric line the coin picks the side
MAX_STEPS = 70                # a detour is longer than the straight way


def _seg_dist(p, a, b):
    """Distance from points p to segments a-b, all [..., 2] -> [...]."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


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


def detour_action(pos, vel, goal, obstacle, coin):
    """Expert displacement [..., 2]: while the straight line to the goal still passes within R_OBS + CLEAR of
    the obstacle, head (with Reach2D's bounded-acceleration controller) for the waypoint beside it on the
    chosen side; after that, for the goal."""
    _, normal = geometry(obstacle, goal)
    side = side_of(pos, obstacle, goal, coin)
    blocked = _seg_dist(obstacle, pos, goal) < R_OBS + CLEAR
    aim = np.where(blocked[..., None], obstacle + side[..., None] * normal * WAYPOINT, goal)
    return R.expert_action(pos, vel, aim)


def rollout(scene, coin, policy=None, max_steps=MAX_STEPS):
    """Run the expert (or policy(pos, vel) -> action) in a scene; returns (positions [T+1, 2], outcome), where
    outcome is 'success', 'obstacle', 'distractor' or 'timeout'. The world's rules, without rendering."""
    pos, vel, rest, path = scene["start"].astype(np.float64), np.zeros(2), 0, [scene["start"]]
    goal, obs = scene["targets"][scene["goal"]], scene["obstacle"]
    for _ in range(max_steps):
        a = R.clip_speed(detour_action(pos, vel, goal, obs, coin) if policy is None else policy(pos, vel))
        new = np.clip(pos + a, -1, 1)
        if _seg_dist(obs, pos, new) < R_OBS:
            return np.array(path + [new]), "obstacle"
        pos, vel = new, a
        path.append(pos)
        d = np.linalg.norm(scene["targets"] - pos, axis=-1)
        if any(d[j] < R.R_TARGET for j in range(len(d)) if j != scene["goal"]):
            return np.array(path), "distractor"
        rest = rest + 1 if d[scene["goal"]] < R.R_TARGET and np.linalg.norm(vel) < R.V_STOP else 0
        if rest >= R.HOLD:
            return np.array(path), "success"
    return np.array(path), "timeout"


def expert_succeeds(scenes, coins, max_steps=MAX_STEPS - 10):
    """For M scenes and coins [M]: does the expert succeed (the world's rules, vectorized; as `rollout`)?"""
    start = np.stack([s["start"] for s in scenes]).astype(np.float64)
    targets = np.stack([s["targets"] for s in scenes])
    gi = np.array([s["goal"] for s in scenes])
    goal, obs, coins = targets[np.arange(len(scenes)), gi], np.stack([s["obstacle"] for s in scenes]), np.asarray(coins)
    others = np.arange(targets.shape[1])[None] != gi[:, None]                   # [M, T] distractor mask
    pos, vel, rest = start, np.zeros_like(start), np.zeros(len(scenes), int)
    alive, ok = np.ones(len(scenes), bool), np.zeros(len(scenes), bool)
    for _ in range(max_steps):
        a = R.clip_speed(detour_action(pos, vel, goal, obs, coins))
        new = np.clip(pos + a, -1, 1)
        alive &= _seg_dist(obs, pos, new) >= R_OBS
        pos, vel = np.where(alive[:, None], new, pos), a
        d = np.linalg.norm(targets - pos[:, None], axis=-1)
        alive &= ~((d < R.R_TARGET) & others).any(1)
        at_rest = (d[np.arange(len(scenes)), gi] < R.R_TARGET) & (np.linalg.norm(vel, axis=-1) < R.V_STOP)
        rest = np.where(at_rest, rest + 1, 0)
        ok |= alive & (rest >= R.HOLD)
        alive &= ~ok
        if not alive.any():
            break
    return ok


def _candidate(rng, n_targets):
    """A Reach2D scene with an obstacle half way to the goal, or None if it fails the geometric checks."""
    s = R.sample_scene(int(rng.integers(2**31 - 1)), n_targets)
    start, goal = s["start"], s["targets"][s["goal"]]
    if np.linalg.norm(goal - start) < 0.9:
        return None
    obstacle = start + rng.uniform(0.45, 0.55) * (goal - start)
    if np.linalg.norm(s["targets"] - obstacle, axis=-1).min() < R_OBS + R.R_TARGET + 0.1:
        return None
    return dict(s, obstacle=obstacle, coin=float(rng.choice([-1.0, 1.0])))


def sample_scenes(seeds, n_targets=R.N_TARGETS):
    """sample_scene for many seeds at once, with the expert check vectorized: the same scenes, faster."""
    rngs, out, todo = [np.random.default_rng(int(s)) for s in seeds], [None] * len(seeds), list(range(len(seeds)))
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


def sample_scene(seed, n_targets=R.N_TARGETS):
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
