"""Run a trained TBD-VLA policy: checkpoints and closed-loop evaluation (the policy, TBDPolicy, is in
policy.py), and the command line that every script reads (parse_config).

    python sample.py                                   # 200 episodes, paper defaults (n_d=2, expectation)
    python sample.py --latency=4 --rtc=rtc             # simulated inference latency with real-time chunking
    python sample.py --episodes=200 --json=out/eval.json --gif=out/rollouts.gif
    python sample.py --perturb=camera --level=3        # robustness: a perturbation at evaluation time only
    python sample.py --ckpt=out/ckpt.pt --world=detour # another world (default: the one it was trained on)
    python sample.py --decoding=mode --temperature=1   # sample one way per token, act on that way alone
    python sample.py metaworld --ckpt=out/ckpt.pt      # Meta-World's unseen configurations (--help: more)

Prints the success rate with its 95% Wilson interval, the median latency per chunk (batch 1) and the
denoising passes per chunk (counted; plus the one grounding pass); --json writes the same numbers (with
how the failures ended and, on the detour world, the side switches), --gif an animation of rollouts that
shows each chunk being decoded block by block. The policy (policy.TBDPolicy) runs as a deployed robot
would: it starts a chunk when `latency` queued actions are left, which run while it is computed. In
this step-by-step simulator the chunk is ready at once, so that schedule alone is the delay: the chunk
reads the observation of `latency` steps before it takes over, as a real delay would give it.
"""
import ast
import json
import math
import os
import sys
import time

import numpy as np
import torch

from data import metaworld as MW
from data import reach2d
from data.perturb import Perturbation
from policy import TBDPolicy, model_inputs
from tbd_checkpoint import load_checkpoint
from tbd_variants import DEFAULTS
from tbd_vla import denormalize

DECODE_KEYS = ("n_d", "decoding", "temperature", "mode_window")   # sample.py's decoding options


def pick_device(device):
    if device != "auto":
        return device
    if torch.cuda.is_available():
        return "cuda"
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return "mps"
    return "cpu"


def wilson_interval(successes, n, z=1.96):
    """95% Wilson score interval for a binomial proportion."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def to_torch(b, device):
    """A numpy batch under LeRobot's keys (reach2d.training_batch, EpisodeDataset.batch) -> tensors on
    `device`, as the model reads it; the RTC prefix only when training-time RTC gives one."""
    out = {}
    for key, value in b.items():
        if key == "action.prefix_steps" and not value.any():
            continue                               # off: the batch is the plain LeRobot one
        out[key] = torch.from_numpy(value).to(device) if isinstance(value, np.ndarray) else value
    return out


def to_batch(obs_list, device):
    """Stack a list of env observations (LeRobot's keys) into one batch of tensors."""
    keys = ("observation.image", "observation.state")
    return to_torch({**{k: np.stack([o[k] for o in obs_list]) for k in keys},
                     "task": [o["task"] for o in obs_list]}, device)


def chunk_side(env, actions):
    """Detour world: the side (+1 / -1) of the obstacle that a planned chunk (actions [T, 2] from env.pos)
    passes on, or 0 when it keeps within the band around the symmetric line (no side yet) or once the agent
    is level with the obstacle or past it (no side left to pick)."""
    from data import detour
    s = env.scene
    axis, normal = detour.geometry(s["obstacle"], env.goal)
    if np.dot(env.pos - s["obstacle"], axis) > -detour.R_OBS:
        return 0
    lateral = ((env.pos + np.cumsum(actions, 0) - s["obstacle"]) @ normal).mean()
    return int(np.sign(lateral)) if abs(lateral) > detour.BAND else 0


def take_over(envs, done, sides, plan):
    """Detour world: a chunk takes over; the side each running episode's executed part passes on, from
    where the agent is now (sides updated in place) -> how many episodes switched sides."""
    switched = 0
    for i, env in enumerate(envs):
        side = 0 if done[i] else chunk_side(env, plan[i])
        switched += side != 0 and sides[i] != 0 and side != sides[i]
        sides[i] = side or sides[i]
    return switched


def evaluate(policy, seeds, device="cpu", perturb=None, outcomes=None, world="reach2d", start_offset=0.0,
             max_steps=None):
    """Run one episode per seed, all in one batch, and return (successes, per-episode success list).
    `outcomes` (a dict) receives how each failure ended: 'touched' (a distractor), 'obstacle' (detour
    world) or 'timeout', with the final distance to the named target; the chunks planned and their
    denoising and grounding passes; on the detour world, under 'side_switches', how often a new chunk
    passed the obstacle on the other side than the chunk before (read from where it takes over); and
    each episode's executed actions ('actions', [T_i, D_a] each) with the steps at which a new chunk's
    first action runs ('boundaries': a chunk planned at step t takes over at t + latency, once the
    queued actions have run)."""
    envs = [reach2d.Reach2D(max_steps, perturb, world, start_offset) for _ in seeds]
    obs = [env.reset(int(s)) for env, s in zip(envs, seeds)]
    done, success = [False] * len(envs), [False] * len(envs)
    sides, switches = [0] * len(envs), 0
    pending = {}                                # detour: {the step a chunk takes over: its executed part}
    counts = {"chunks": 0, "passes": 0, "grounding_passes": 0}
    executed = [[] for _ in envs]
    boundaries = []
    policy.reset()
    t = 0
    while not all(done):
        before = policy.last_chunk()
        actions = policy.select_action(to_batch(obs, device)).float().cpu().numpy()
        chunk = policy.last_chunk()
        if chunk is not before:                                          # a new chunk: count its passes
            start = t                                                    # the first chunk: at once
            if before is not None:          # a re-plan takes over once the queued actions have run
                start = t + getattr(policy, "latency", 0)                # a LeRobot policy: no delay
                boundaries.append(start)
            counts["chunks"] += 1
            counts["passes"] += chunk["passes"]
            counts["grounding_passes"] += chunk.get("grounding_passes", 0)
            if world == "detour":                                        # which way, from where it starts
                pending[start] = chunk["actions"][:, chunk["start"]:].float().cpu().numpy()
        if t in pending:                                                 # a chunk takes over now
            switches += take_over(envs, done, sides, pending.pop(t))
        for i, env in enumerate(envs):
            if done[i]:
                continue
            executed[i].append(actions[i])
            obs[i], _, terminated, truncated, info = env.step(actions[i])
            done[i], success[i] = terminated or truncated, info["is_success"]
            if done[i] and outcomes is not None:
                end = ("success" if success[i] else "obstacle" if info.get("hit_obstacle") else
                       "touched" if info["touched_distractor"] else "timeout")
                outcomes.setdefault(end, []).append(float(np.linalg.norm(env.pos - env.goal)))
        t += 1
    if outcomes is not None:
        outcomes.update(counts, side_switches=switches, actions=[np.stack(a) for a in executed],
                        boundaries=boundaries)
    return sum(success), success


def boundary_continuity(actions, boundaries):
    """How much the executed action changes where a new chunk takes over, against inside a chunk
    (real-time chunking's promise, Black et al.): actions, one [T_i, D_a] array per episode; boundaries,
    the steps at which a new chunk's first action runs. -> the mean change |a_t - a_{t-1}| at boundary
    steps, at the other steps, and the mean over episodes of each one's largest boundary change (nan where
    no episode has a step of that kind)."""
    at = set(boundaries)
    jumps, inner, largest = [], [], []
    for a in actions:
        change = np.linalg.norm(np.diff(a, axis=0), axis=-1)             # [T_i - 1]: step t against t - 1
        is_boundary = np.array([t + 1 in at for t in range(len(change))], dtype=bool)
        jumps += list(change[is_boundary])
        inner += list(change[~is_boundary])
        if is_boundary.any():
            largest.append(change[is_boundary].max())
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")
    return {"boundary_change": mean(jumps), "inner_change": mean(inner),
            "largest_boundary_change": mean(largest)}


def chunk_latency_ms(policy, seeds, horizon=None, warmup=5, repeats=50, device="cpu", frozen_steps=0,
                     world="reach2d"):
    """Median wall time of one chunk decoded by the policy at batch 1, after warm-up (with RTC, the first
    frozen_steps timesteps are in-painted, as the policy does, so a fully frozen block costs no pass)."""
    frozen = None
    if frozen_steps:
        frozen = torch.zeros(1, frozen_steps * policy.model.cfg.D_a, dtype=torch.long, device=device)
    env = reach2d.Reach2D(world=world)
    obs = [to_batch([env.reset(int(s))], device) for s in seeds[: max(1, min(len(seeds), repeats))]]
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        with torch.no_grad():
            policy.decode(obs[i % len(obs)], horizon, frozen)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times[warmup:]))


def run_eval(model, episodes=200, H_a=None, latency=0, rtc="rtc", device="cpu", seed_offset=0, perturb=None,
             freeze="executed", world="reach2d", start_offset=0.0, latency_repeats=50, max_steps=None,
             soft=None, grounding=None, **decode):
    """Closed-loop success on the held-out seeds seed_offset..+episodes, with the decoding options `decode`
    (n_d, decoding, temperature, ...; default: the checkpoint's), and how the failures ended; the latency
    per chunk is the median of latency_repeats calls. max_steps: episodes end sooner (a smoke run).
    soft=(steps, width): RTC's last `steps` frozen timesteps as a prior (TBDPolicy's soft); grounding: the
    model's grounding part (tbd_checkpoint.load_checkpoint gives it)."""
    seeds = list(range(seed_offset, seed_offset + episodes))           # held-out: below TRAIN_SEED_MIN
    if max(seeds) >= reach2d.TRAIN_SEED_MIN:
        raise ValueError(f"evaluation seeds must stay below {reach2d.TRAIN_SEED_MIN} (training seeds)")
    decode = {k: v for k, v in decode.items() if v is not None}
    policy = TBDPolicy(model, grounding, H_a=H_a, latency=latency, rtc=rtc, freeze=freeze, soft=soft,
                       **decode)
    outcomes = {}
    wins, _ = evaluate(policy, seeds, device, perturb, outcomes, world, start_offset, max_steps)
    lo, hi = wilson_interval(wins, len(seeds))
    timeouts = outcomes.get("timeout", [])
    horizon = policy.H_a + (latency if rtc != "none" else 0)
    chunks = max(outcomes["chunks"], 1)
    return {"success_rate": wins / len(seeds), "episodes": len(seeds), "ci95": [lo, hi],
            "latency_ms_median": chunk_latency_ms(policy, seeds, horizon, device=device,
                                                  repeats=latency_repeats,
                                                  frozen_steps=latency if rtc == "rtc" else 0, world=world),
            "forward_passes_per_chunk": outcomes["passes"] / chunks,                 # denoising passes
            "grounding_passes_per_chunk": outcomes["grounding_passes"] / chunks,
            **{k: decode.get(k, DEFAULTS[k] if k in DEFAULTS else getattr(model.cfg, k))
               for k in DECODE_KEYS},
            "H_a": policy.H_a,
            "latency": latency, "rtc": rtc, "freeze": freeze, "soft": soft,
            "threads": torch.get_num_threads(),
            "device": device,
            "perturb": None if perturb is None else [perturb.kind, perturb.level],
            # how the failures ended
            "touched": len(outcomes.get("touched", [])), "timeout": len(timeouts),
            "timeout_near": sum(d < 2 * reach2d.R_TARGET for d in timeouts), "world": world,
            "obstacle": len(outcomes.get("obstacle", [])), "side_switches": outcomes["side_switches"],
            **boundary_continuity(outcomes["actions"], outcomes["boundaries"])}


@torch.no_grad()
def grounding_misses(model, grounding, seeds, device="cpu", world="reach2d", far=0.1):
    """How often the goal query's answer misses, at the first frame of held-out scenes: ('goal', the
    share more than `far` off the target the scene names; 'word', the same share over instructions
    re-pointed at each target in the scene, "reach the <colour> target": a model that reads the image
    and not the word misses two in three of those). None when the model has no goal query."""
    if grounding is None or not grounding.cfg.goal_query:
        return None
    obs, named, targets = [], [], []
    for seed in seeds:
        env = reach2d.Reach2D(world=world)
        o = env.reset(int(seed))
        for colour, xy in zip(env.scene["colours"], env.scene["targets"]):
            obs.append({**o, "task": reach2d.PHRASES[0].format(colour)})
            named.append(bool(np.allclose(xy, env.goal)))
            targets.append(xy)
    was_training = model.training
    model.eval()
    images, state, tasks = model_inputs(model, to_batch(obs, device))
    with torch.no_grad():
        _, answer, _ = grounding.answer(model, model.embed_prefix(images, state, tasks), state.float())
    model.train(was_training)
    off = (answer[:, :2].cpu() - torch.tensor(np.stack(targets), dtype=torch.float32)).norm(dim=-1) > far
    return {"goal": off[torch.tensor(named)].float().mean().item(), "word": off.float().mean().item()}


# ---- Meta-World: the same closed loop for every policy (the world is data/metaworld.py's) ------------

def metaworld_rollout(policy, task, episodes=MW.EVAL_EPISODES, device="cpu", image_size=MW.IMAGE_SIZE,
                      camera=MW.CAMERA, split="test", max_steps=MW.MAX_STEPS, batch=25):
    """Closed loop on unseen episodes of one task, the same code for every policy: this project's
    TBDPolicy, or a LeRobot policy between its processors (lerobot_plugin/evaluate.Processed). Each step
    the policy gets LeRobot's batch (sample.to_batch) and returns one action per episode; `batch`
    episodes run at a time, in lockstep. Episode i: configuration i % 50 of the evaluation block `split`,
    reset seed MW.EVAL_SEEDS[split] + i. Returns [(success, steps)] per episode."""
    worlds = [MW.MetaWorld(task, split, image_size, camera, max_steps) for _ in range(min(batch, episodes))]
    first = MW.EVAL_SEEDS[split]
    out = []
    for start in range(0, episodes, batch):
        seeds = range(first + start, first + min(episodes, start + batch))
        obs = [w.reset(s) for w, s in zip(worlds, seeds)]
        ended = [None] * len(obs)                                    # (success, steps) once it ends
        policy.reset()
        while any(e is None for e in ended):
            actions = policy.select_action(to_batch(obs, device)).float().cpu().numpy()
            for i in range(len(obs)):
                if ended[i] is None:
                    obs[i], _, done, truncated, info = worlds[i].step(actions[i])
                    ended[i] = (info["is_success"], worlds[i].t) if done or truncated else None
        out += ended
    for w in worlds:
        w.close()
    return out


def metaworld_chunk_ms(policy, task, device="cpu", image_size=MW.IMAGE_SIZE, camera=MW.CAMERA,
                       repeats=20):
    """Median wall time of planning one chunk at batch 1 on a test scene: the first select_action after
    reset(), which plans for every policy here (its action queue is empty), LeRobot's ones included."""
    world = MW.MetaWorld(task, "test", image_size, camera)
    b = to_batch([world.reset(MW.EVAL_SEED)], device)
    world.close()
    times = []
    for _ in range(repeats + 1):                       # the first one warms up
        policy.reset()
        t0 = time.perf_counter()
        policy.select_action(b)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times[1:]))


def metaworld_evaluate(policy, tasks=tuple(MW.TASKS), episodes=MW.EVAL_EPISODES, device="cpu",
                       image_size=MW.IMAGE_SIZE, camera=MW.CAMERA, log=print, max_steps=MW.MAX_STEPS,
                       split="test"):
    """Success per task over `episodes` unseen episodes of the block `split` (rollout), its Wilson
    interval, the steps of the successful ones, the mean over the tasks and the time per chunk (chunk_ms,
    on the first task)."""
    r = {"tasks": {}, "episodes_per_task": episodes, "image_size": image_size, "camera": camera,
         "split": split}
    for task in tasks:
        t0 = time.time()
        ends = metaworld_rollout(policy, task, episodes, device, image_size, camera, split, max_steps)
        wins = sum(s for s, _ in ends)
        steps = [n for s, n in ends if s]
        r["tasks"][task] = {"successes": wins, "episodes": episodes, "success_rate": wins / episodes,
                            "ci95": list(wilson_interval(wins, episodes)),
                            "mean_steps": float(np.mean(steps)) if steps else None}
        lo, hi = r["tasks"][task]["ci95"]
        log(f"{task}: success {wins}/{episodes} = {wins / episodes:.0%} (95% CI {lo:.0%}-{hi:.0%}), "
            f"{time.time() - t0:.0f}s")
    rates = [v["success_rate"] for v in r["tasks"].values()]
    wins = sum(v["successes"] for v in r["tasks"].values())
    r["mean_success"] = float(np.mean(rates))
    r["pooled_ci95"] = list(wilson_interval(wins, episodes * len(tasks)))
    r["chunk_ms_median"] = metaworld_chunk_ms(policy, tasks[0], device, image_size, camera)
    return r


def metaworld_load_policy(ckpt="", lerobot="", device="cpu", **decode):
    """(policy, image_size, camera): a train.py checkpoint as a TBDPolicy (with the decoding options
    `decode`: H_a, n_d, ...) and the camera of its file, or a LeRobot pretrained_model folder (any policy
    type) between its saved processors, with MW.CAMERA (data/metaworld_benchmark.sh's datasets)."""
    if bool(ckpt) == bool(lerobot):
        raise SystemExit("give one of --ckpt=<train.py checkpoint> or --lerobot=<pretrained_model folder>")
    if ckpt:
        model, grounding, saved = load_checkpoint(ckpt, device)
        camera = saved.get("camera", MW.CAMERA)
        return TBDPolicy(model.eval(), grounding, **decode), model.cfg.image_size, camera
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "lerobot_plugin"))
    from evaluate import load
    runner = load(lerobot, device)
    return runner, runner.policy.config.input_features["observation.image"].shape[-1], MW.CAMERA


def metaworld_main(argv):
    """python sample.py metaworld --ckpt=CKPT | --lerobot=DIR [--episodes=50 --split=test2 --json=OUT]"""
    args = {"ckpt": "", "lerobot": "", "episodes": MW.EVAL_EPISODES, "tasks": ",".join(MW.TASKS),
            "json": "", "device": "cpu", "camera": None,
            "H_a": None, "n_d": None, "decoding": None,                 # None: the checkpoint's
            "max_steps": MW.MAX_STEPS, "split": "test"}                    # test2: the second block
    if "-h" in argv or "--help" in argv:
        print(METAWORLD_USAGE + "\nkeys (--key=value): " + ", ".join(f"{k}={v!r}" for k, v in args.items()))
        raise SystemExit(0)
    parse_config(args, argv)
    tasks = tuple(args["tasks"].split(","))
    decode = {k: args[k] for k in ("H_a", "n_d", "decoding") if args[k] is not None}
    if decode and not args["ckpt"]:
        raise SystemExit(f"{sorted(decode)}: decoding options of a --ckpt (train.py's), not of --lerobot")
    policy, size, trained_on = metaworld_load_policy(args["ckpt"], args["lerobot"], args["device"], **decode)
    camera = args["camera"] or trained_on             # None: the camera of the training file
    if camera != trained_on:
        print(f"note: evaluating through camera {camera!r}, trained through {trained_on!r}")
    if args["split"] not in MW.EVAL_SEEDS:
        raise SystemExit(f"--split={args['split']!r}: evaluate on one of {list(MW.EVAL_SEEDS)}")
    r = metaworld_evaluate(policy, tasks, args["episodes"], args["device"], size, camera,
                           max_steps=args["max_steps"], split=args["split"])
    lo, hi = r["pooled_ci95"]
    print(f"{args['split']}: mean success over {len(tasks)} tasks: {r['mean_success']:.1%} (pooled 95% CI "
          f"{lo:.1%}-{hi:.1%}), "
          f"{r['chunk_ms_median']:.1f} ms per chunk (batch 1)")
    if args["json"]:
        with open(args["json"], "w") as f:
            json.dump({**r, "ckpt": args["ckpt"], "lerobot": args["lerobot"], "decode": decode}, f, indent=2)
    return r




METAWORLD_USAGE = """Evaluate a policy on Meta-World's unseen configurations (data/metaworld.py's world).

    python sample.py metaworld --ckpt=out/ckpt.pt --json=eval.json   # a train.py checkpoint
    python sample.py metaworld --ckpt=out/ckpt.pt --split=test2      # the second block of unseen ones
    python sample.py metaworld --lerobot=OUT/checkpoints/last/pretrained_model   # act, diffusion, tbd_vla
A checkpoint is evaluated through the camera its file was recorded with (--camera overrides it).
"""


def format_result(r):
    return (f"success {r['success_rate']:.1%} over {r['episodes']} episodes (95% CI "
            f"{r['ci95'][0]:.1%}-{r['ci95'][1]:.1%}) | "
            f"latency/chunk {r['latency_ms_median']:.1f} ms (median, batch 1, {r['threads']} threads, "
            f"{r['device']}) | "
            f"denoising passes/chunk {r['forward_passes_per_chunk']:.2f} "
            f"(+{r['grounding_passes_per_chunk']:.0f} grounding)")


def write_gif(model, path, seeds, scale=6, world="reach2d", grounding=None, **decode):
    """Animate rollouts: at each re-plan, one frame per denoising step shows the committed waypoints."""
    from PIL import Image, ImageDraw
    block_rgb = [(255, 120, 0), (0, 220, 220), (220, 0, 220), (160, 255, 0)]
    frames, size = [], reach2d.IMG * scale
    to_px = lambda xy: ((xy[0] + 1) / 2 * size, (1 - xy[1]) / 2 * size)
    for seed in seeds:
        env, policy = reach2d.Reach2D(world=world), TBDPolicy(model, grounding, **decode)
        obs, done, info = env.reset(int(seed)), False, {}
        while not done:
            before = policy.last_chunk()
            action = policy.select_action(to_batch([obs], "cpu"))[0].numpy()
            chunk = policy.last_chunk()
            for step in chunk["trace"] if chunk is not before else []:          # a new chunk's passes
                tokens = step["tokens"][0]
                committed = (tokens.view(-1, model.cfg.D_a) >= 0).all(-1)   # [K_exec*B] -> [K_exec*m, D_a]
                u = model.centres[tokens.clamp_min(0)].view(-1, model.cfg.D_a)
                acts = denormalize(u, model.action_lo, model.action_hi).numpy()
                img = Image.fromarray(obs["observation.image"]).resize((size, size), Image.NEAREST)
                draw, p = ImageDraw.Draw(img), env.pos.copy()
                for t, a in enumerate(acts):
                    p = p + a
                    if committed[t]:
                        x, y = to_px(p)
                        draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=block_rgb[(t // model.cfg.m) % 4])
                draw.text((2, 2), f"{obs['task']}  block {step['block']} step {step['step'] + 1}",
                          fill=(255, 255, 255))
                frames.append(img)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            img = Image.fromarray(obs["observation.image"]).resize((size, size), Image.NEAREST)
            ImageDraw.Draw(img).text((2, 2),
                                     f"{obs['task']}  t={env.t}" + ("  success"
                                                                    if info.get("is_success") else ""),
                                     fill=(255, 255, 255))
            frames.append(img)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=120, loop=0)


# ---- config (python sample.py --key=value; None: the checkpoint's) --------------------------------
CONFIG = dict(
    ckpt="out/ckpt.pt",
    episodes=200,
    n_d=None,                # denoising steps per block
    decoding=None,           # 'expectation', 'argmax', or 'mode': the expectation near the committed bin only
    temperature=None,        # > 0: sample the committed bins (0: the most likely)
    mode_window=None,        # 'mode': bins on either side of the committed one
    H_a=None,                # executed actions per chunk
    latency=0,               # simulated inference latency in env steps
    rtc="rtc",               # what to do with latency: 'none', 'naive' or 'rtc'
    freeze="executed",       # RTC: in-paint the executed actions' bins, or the last chunk's tokens ('tokens')
    seed_offset=0,           # first held-out episode seed (a second block: 10000)
    json="",                 # write the results as JSON to this path
    gif="",                  # write an animated GIF of a few rollouts to this path
    gif_episodes=3,
    device="auto",
    perturb="",              # an evaluation-time perturbation (robustness): one of data/perturb.py's TYPES
    level=1,                 # its severity, 0 (none) to 5
    world="",                # '': the world it was trained on
)
# ----------------------------------------------------------------------------------------------------------


def parse_config(config, argv, extra=None, script=None):
    """The command line of every script, nanoGPT's: each --key=value overrides config[key] with a Python
    literal (a bare word is a string) of the default's type (an int passes for a float; a default None
    takes any), and --flag alone sets a bool flag. extra: {key: default} of more valid keys, which are
    returned but not set (train.py's model options). Unknown keys and wrong types are errors that list the
    valid keys; --help prints config_usage(*script), script being (docstring, path), read only then.
    Returns {key: value} of the keys given."""
    defaults = {**(extra or {}), **config}
    valid = ", ".join(sorted(defaults))
    given = {}
    for arg in argv:
        if arg in ("-h", "--help"):
            print(config_usage(*script) if script else "")
            raise SystemExit(0)
        key, eq, text = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        if not eq and isinstance(defaults.get(key), bool):
            text = "True"                                     # --quick means --quick=True
        elif not key or not eq:
            raise SystemExit(f"bad argument {arg!r}: use --key=value. Valid keys: {valid}")
        if key not in defaults:
            raise SystemExit(f"unknown config key {key!r}. Valid keys: {valid}")
        given[key] = config_value(key, defaults[key], text)
    config.update({k: v for k, v in given.items() if k in config})
    return given


def config_value(key, default, text):
    """The value of --key=text: a literal of the default's type, else an error that names both."""
    try:
        val = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        val = text                                            # a bare word is a string
    if isinstance(default, str) and not isinstance(val, str):
        val = text                                            # --seeds=0,1,2 stays the string typed
    if default is None:
        return val
    if isinstance(default, float) and type(val) is int:
        return float(val)
    if type(val) is not type(default):
        raise SystemExit(f"--{key} expects {type(default).__name__} (default {default!r}), got {val!r}")
    return val


def config_usage(doc, path):
    """--help's text: the script's docstring and its config block (the lines from '# ---- config' to the
    next '# ----')."""
    lines = open(path, encoding="utf-8").read().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("# ---- config"))
    end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("# ----"))
    return "\n".join([doc.strip(), "", *lines[start:end]])


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["metaworld"]:
        return metaworld_main(argv[1:])
    args = dict(CONFIG)
    parse_config(args, argv, script=(__doc__, __file__))
    device = pick_device(args["device"])
    model, grounding, ckpt = load_checkpoint(args["ckpt"], device)
    model.eval()
    world = args["world"] or ckpt.get("train_config", {}).get("world", "reach2d")
    perturb = Perturbation(args["perturb"], args["level"]) if args["perturb"] else None
    decode = {k: args[k] for k in DECODE_KEYS}
    r = run_eval(model, args["episodes"], args["H_a"], args["latency"], args["rtc"], device,
                 seed_offset=args["seed_offset"], perturb=perturb, freeze=args["freeze"], world=world,
                 grounding=grounding, **decode)
    print(format_result(r))
    if args["json"]:
        with open(args["json"], "w") as f:
            json.dump(r, f, indent=2)
    if args["gif"]:
        # None: the checkpoint's
        write_gif(model.cpu(), args["gif"], list(range(args["gif_episodes"])), world=world,
                  grounding=grounding, **decode)
        print(f"wrote {args['gif']}")
    return r


if __name__ == "__main__":
    main()
