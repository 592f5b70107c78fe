"""Reproduce the paper's analyses on the toy world; prints markdown tables.

    python bench.py                         # every part (tens of minutes on 2 cores)
    python bench.py --part=speed,growth     # only some parts: design, latency, speed, growth, training, robustness, demos, step_cost, step_profile
    python bench.py --quick                 # a smoke run of every part (tiny models, 2 steps, 3 episodes)

Every success rate is over the same held-out episode seeds (0..episodes-1), with its 95% Wilson interval.
Checkpoints are trained with train.py into --runs (reused when they exist) with the same budget each.
"""
import argparse
import ast
import inspect
import json
import math
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

import sample
from data import reach2d
from sample import load_checkpoint, pick_device, to_batch, wilson_interval
from policy import TBDPolicy, model_inputs, model_loss
from tbd_vla import KVCache, TBDConfig, TBDVLA, denormalize, expectation_decode, goal_label, masked_cross_entropy

ROOT = os.path.dirname(os.path.abspath(__file__))


def run_name(overrides, seed):
    short = lambda k, v: os.path.splitext(os.path.basename(v))[0] if k == "dataset" else v   # a file by its name
    tag = "_".join(f"{k}{short(k, v)}" for k, v in overrides.items()) or "default"
    return f"{tag}_seed{seed}"


def train_run(args, overrides, budget, seed=0, curve=False):
    """Train (or reuse) runs/<run_name>/ckpt.pt with train.py; returns (model, its training curve).

    With curve=True the run evaluates every --eval_interval steps on the held-out episodes and the log is
    kept in the run's folder as train.log; the curve is the list of its EVAL lines (empty if none)."""
    overrides = {**({"world": args.world} if args.world != "reach2d" else {}), **overrides}
    out = os.path.join(args.runs, run_name(overrides, seed))
    ckpt, log_path = os.path.join(out, "ckpt.pt"), os.path.join(out, "train.log")
    if args.reuse_only and not os.path.exists(ckpt):
        return None, []                                       # reported as "not trained" by the caller
    if not os.path.exists(ckpt) or args.retrain or (curve and not os.path.exists(log_path)):
        evals = [f"--eval_interval={args.eval_interval}", f"--eval_episodes={args.episodes}", "--eval_block2=-1"] \
            if curve else ["--eval_episodes=0"]
        cmd = [sys.executable, "train.py", f"--out_dir={out}", f"--seed={seed}", *evals, *budget,
               *(f"--{k}={v}" for k, v in overrides.items())]
        print(f"  training: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        log = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
        with open(log_path, "w") as f:
            f.write(log)
    model, _ = load_checkpoint(ckpt, args.device)
    lines = open(log_path).read().splitlines() if os.path.exists(log_path) else []
    return model.eval(), [json.loads(l.split("EVAL ", 1)[1]) for l in lines if l.startswith("EVAL ")]


def run_eval(model, episodes, **kw):
    """sample.run_eval on the world that bench.py was asked for (--world), with --decode's decoding options
    (a row's own options win)."""
    kw.setdefault("latency_repeats", ARGS.repeats // 2)         # --quick: a smoke figure, not a timing
    return sample.run_eval(model, episodes, world=ARGS.world, **{**ARGS.decode, **kw})


def pooled(results):
    """Success pooled over the seeds' episodes, with its Wilson interval, and each seed's own rate."""
    wins = sum(round(r["success_rate"] * r["episodes"]) for r in results)
    n = sum(r["episodes"] for r in results)
    lo, hi = wilson_interval(wins, n)
    each = " / ".join(f"{100 * r['success_rate']:.1f}" for r in results)
    return f"{wins / n:.1%} [{lo:.0%}, {hi:.0%}] ({each})"


def time_to(curve, target, steps=False):
    """The first evaluation at or above target: its training time and step (or the step alone)."""
    hit = next((e for e in curve if e["success_rate"] >= target), None)
    if hit is None:
        return "not reached"
    return str(hit["iter"]) if steps else f"{hit['train_seconds']:.0f} s (step {hit['iter']})"


def block_headers(args):
    """The two held-out blocks' column headers, for the episode count in use."""
    return f"seeds 0-{args.episodes - 1} | seeds 10000-{10000 + args.episodes - 1}"


def cell(r):
    return f"{r['success_rate']:.1%} [{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}]"


def median_ms(fn, repeats, warmup=5):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


# ---- 1. design choices ------------------------------------------------------------------------------
DESIGN_ROWS = [  # (row name, the decoder it stands for, block size m (one trained model per m and seed), eval settings)
    # every row names its decoding rule, so that its label holds on both worlds (their default rules differ);
    # B = m * D_a tokens per block, so n_d = B commits one token per denoising step
    ("m=1, n_d=1, expectation", "temporally autoregressive, one timestep per block", 1, dict(n_d=1, decoding="expectation")),
    ("m=1, n_d=1, argmax", "", 1, dict(n_d=1, decoding="argmax")),
    ("m=1, n_d=B=2, expectation", "the same, token by token", 1, dict(n_d=2, decoding="expectation")),
    ("m=1, n_d=B=2, argmax", "", 1, dict(n_d=2, decoding="argmax")),
    ("m=4, n_d=1, expectation", "", 4, dict(n_d=1, decoding="expectation")),
    ("m=4, n_d=1, argmax", "", 4, dict(n_d=1, decoding="argmax")),
    ("m=4, n_d=2, expectation (the paper's rule, the Reach2D default)", "", 4, dict(n_d=2, decoding="expectation")),
    ("m=4, n_d=2, argmax", "", 4, dict(n_d=2, decoding="argmax")),
    ("m=4, n_d=B=8, expectation", "token by token in a block (autoregressive token VLAs)", 4, dict(n_d=8, decoding="expectation")),
    ("m=4, n_d=B=8, argmax (the detour default)", "", 4, dict(n_d=8, decoding="argmax")),
    ("m=16, n_d=1, expectation", "one-shot parallel decoding (OpenVLA-OFT)", 16, dict(n_d=1, decoding="expectation")),
    ("m=16, n_d=1, argmax", "", 16, dict(n_d=1, decoding="argmax")),
    ("m=16, n_d=2, expectation", "discrete diffusion over the whole chunk (Discrete Diffusion VLA)", 16, dict(n_d=2, decoding="expectation")),
    ("m=16, n_d=2, argmax", "", 16, dict(n_d=2, decoding="argmax")),
    ("m=16, n_d=B=32, expectation", "the whole chunk token by token", 16, dict(n_d=32, decoding="expectation")),
    ("m=16, n_d=B=32, argmax", "", 16, dict(n_d=32, decoding="argmax")),
    ("m=4, n_d=2, mode-local expectation", "the expectation over the bins within 3 of the argmax", 4, dict(n_d=2, decoding="mode")),
    ("m=16, n_d=1, mode-local expectation", "", 16, dict(n_d=1, decoding="mode")),
]


def design_overrides(world, m):
    """train.py options for the design table's block size m: none for the default m = 4; a world whose default
    n_d exceeds the B = m * D_a tokens of a smaller block (the detour world's n_d = 8 at m = 1) trains with
    n_d = B, which training does not read (only its evaluation does)."""
    if m == TBDConfig.m:
        return {}
    n_d = reach2d.WORLD_OPTIONS[world].get("n_d", TBDConfig.n_d)
    return {"m": m, **({"n_d": m * TBDConfig.D_a} if n_d > m * TBDConfig.D_a else {})}


def part_design(args):
    print(f"\n### Design choices (world {args.world}; training seeds {args.seeds}, {args.episodes} episodes each; "
          f"success pooled over the seeds [95% CI] (each seed))\n")
    print(f"| configuration | stands for | {block_headers(args)} | "
          "obstacle hits | distractor hits | passes/chunk (counted) | ceil(H_a/m)*n_d | latency/chunk (ms, median over seeds) |")
    print("|---|---|---|---|---|---|---|---|---|")
    models, have = {}, {}
    for name, peer, m, ev in filter(lambda r: wanted(args, r[0]), DESIGN_ROWS):
        if m not in models:
            trained = [train_run(args, design_overrides(args.world, m), args.budget, s)[0] for s in args.seeds]
            models[m] = [x for x in trained if x is not None]
            have[m] = [s for s, x in zip(args.seeds, trained) if x is not None]  # --reuse_only: say which exist
        if not models[m]:
            print(f"| {name} | {peer} | not trained | | | | | | |", flush=True)
            continue
        name += f" (seeds {have[m]})" if len(have[m]) < len(args.seeds) else ""
        rs = [run_eval(x, args.episodes, device=args.device, **ev) for x in models[m]]
        rs2 = [run_eval(x, args.episodes, device=args.device, seed_offset=10000, **ev) for x in models[m]]
        n_d, c = ev.get("n_d", models[m][0].cfg.n_d), models[m][0].cfg
        hits = lambda key: f"{sum(r[key] for r in rs)} / {sum(r[key] for r in rs2)}"      # on block 1 / block 2
        print(f"| {name} | {peer} | {pooled(rs)} | {pooled(rs2)} | {hits('obstacle')} | {hits('touched')} | "
              f"{statistics.mean(r['forward_passes_per_chunk'] for r in rs):.2f} | {math.ceil(c.H_a / c.m) * n_d} | "
              f"{statistics.median(r['latency_ms_median'] for r in rs):.1f} |", flush=True)


# ---- 1a. decoders side by side on the same checkpoints ----------------------------------------------------
DECODER_ROWS = [  # (row, decoding options): the paper's rule, its ablation, and the rules that commit to one way
    ("expectation, n_d=1 (one shot)", dict(decoding="expectation", temperature=0.0, n_d=1)),
    ("argmax, n_d=1 (one shot)", dict(decoding="argmax", temperature=0.0, n_d=1)),
    ("expectation, n_d=2 (paper)", dict(decoding="expectation", temperature=0.0, n_d=2)),
    ("argmax, n_d=2", dict(decoding="argmax", temperature=0.0, n_d=2)),
    ("mode-local, n_d=2", dict(decoding="mode", temperature=0.0, n_d=2)),
    ("sampled (T=1), expectation, n_d=2", dict(decoding="expectation", temperature=1.0, n_d=2)),
    ("sampled (T=1), the committed bin, n_d=2", dict(decoding="argmax", temperature=1.0, n_d=2)),
    ("sampled (T=1), mode-local, n_d=2", dict(decoding="mode", temperature=1.0, n_d=2)),
    ("sampled (T=0.5), mode-local, n_d=2", dict(decoding="mode", temperature=0.5, n_d=2)),
    ("expectation, n_d=4", dict(decoding="expectation", temperature=0.0, n_d=4)),
    ("argmax, n_d=4", dict(decoding="argmax", temperature=0.0, n_d=4)),
    ("expectation, n_d=8 (token by token)", dict(decoding="expectation", temperature=0.0, n_d=8)),
    ("argmax, n_d=8 (token by token)", dict(decoding="argmax", temperature=0.0, n_d=8)),
    ("sampled (T=1), mode-local, n_d=8", dict(decoding="mode", temperature=1.0, n_d=8)),
    # how many steps a chunk executes before the policy re-plans (the detour default H_a = m = 4: one block)
    ("expectation, n_d=2 (paper), H_a=8 (two blocks a chunk)", dict(decoding="expectation", temperature=0.0, n_d=2, H_a=8)),
    ("expectation, n_d=2 (paper), H_a=2 (half a block)", dict(decoding="expectation", temperature=0.0, n_d=2, H_a=2)),
    ("argmax, n_d=8 (token by token), H_a=8 (two blocks a chunk)", dict(decoding="argmax", temperature=0.0, n_d=8, H_a=8)),
    ("argmax, n_d=8 (token by token), H_a=2 (half a block)", dict(decoding="argmax", temperature=0.0, n_d=8, H_a=2)),
]


def decode(model, obs, **kw):
    """model.decode_chunk on a batched observation dict (policy.model_inputs turns it into tensors)."""
    return model.decode_chunk(*model_inputs(model, obs), **kw)


def wanted(args, row):
    """--rows: keep a row whose name contains any of the comma-separated strings ('' keeps every row)."""
    return not args.rows or any(k in row for k in args.rows.split(","))


def part_decoders(args):
    """Every decoding rule on the same default checkpoints (one per training seed), both held-out blocks."""
    print(f"\n### Decoders side by side (world {args.world}; the default checkpoints of training seeds {args.seeds}, "
          f"{args.episodes} episodes per block, the checkpoint's H_a unless a row says; "
          f"pooled success [95% CI] (each seed))\n")
    print(f"| decoder | {block_headers(args)} | obstacle hits | "
          "side switches | passes/chunk |")
    print("|---|---|---|---|---|---|")
    models = [m for m in (train_run(args, {}, args.budget, s)[0] for s in args.seeds) if m is not None]
    for name, ev in filter(lambda r: wanted(args, r[0]), DECODER_ROWS):
        rs = [run_eval(m, args.episodes, device=args.device, **ev) for m in models]
        rs2 = [run_eval(m, args.episodes, device=args.device, seed_offset=10000, **ev) for m in models]
        total = lambda key: f"{sum(r[key] for r in rs)} / {sum(r[key] for r in rs2)}"
        print(f"| {name} | {pooled(rs)} | {pooled(rs2)} | {total('obstacle')} | {total('side_switches')} | "
              f"{statistics.mean(r['forward_passes_per_chunk'] for r in rs):.2f} |", flush=True)


# ---- 1b. expectation decoding under two modes ---------------------------------------------------------
def two_modes(p, window=3, min_mass=0.2):
    """Is a token's distribution p [N_b] bimodal: besides the argmax's mode (the mass within `window` bins of
    it), a second mode more than 2 * window + 1 bins away that holds at least `min_mass`?"""
    i = int(p.argmax())
    far = p.clone()
    far[max(0, i - 2 * window - 1): i + 2 * window + 2] = 0
    j = int(far.argmax())
    return float(p[max(0, j - window): j + window + 1].sum()) >= min_mass


def part_modes(args):
    """How often the first tokens of an episode's first chunk are bimodal, and what each decoding rule makes
    of the first action: its component along the obstacle's normal (0 = straight at the obstacle)."""
    from data import detour
    print(f"\n### Expectation decoding under two modes (world {args.world}, m=4, training seeds {args.seeds}; the first "
          f"chunk of episodes 0-{args.episodes - 1}, where the start lies on the symmetric line)\n")
    print("| seed | bimodal among the tokens committed by block 0's first pass | bimodal among the tokens of timestep 0 | "
          "mean abs. first action across the symmetric line: expectation / mode-local / argmax (the expert's) |")
    print("|---|---|---|---|")
    env = reach2d.Reach2D(world=args.world)
    obs, scenes = [], []
    for s in range(args.episodes):                            # the same first observations for every seed
        obs.append(env.reset(s))
        scenes.append(env.scene)
    if args.world == "detour":
        normals = np.stack([detour.geometry(s["obstacle"], s["targets"][s["goal"]])[1] for s in scenes])
        expert = np.stack([detour.detour_action(s["start"], np.zeros(2), s["targets"][s["goal"]], s["obstacle"], s["coin"])
                           for s in scenes])
    for seed in args.seeds:
        model, _ = train_run(args, {}, args.budget, seed)
        if model is None:
            continue
        with torch.no_grad():
            out = decode(model, to_batch(obs, args.device))
        p0 = out["probs"][:, :model.cfg.D_a].cpu()                               # [N, D_a, N_b]: timestep 0
        bimodal = sum(two_modes(p) for p in p0.reshape(-1, p0.shape[-1]))
        first = out["trace"][0]["tokens"] >= 0                                   # committed by the first pass
        firsts = out["probs"][first].cpu()                                       # [n, N_b]
        bimodal_first = sum(two_modes(p) for p in firsts)
        cells = "-"
        if args.world == "detour":                             # expectation, mode-local, argmax (window 0)
            across = []
            for window in (None, model.cfg.mode_window, 0):
                a0 = denormalize(expectation_decode(p0, model.centres.cpu(), window), model.action_lo.cpu(),
                                 model.action_hi.cpu())
                across.append(f"{np.abs((a0.numpy() * normals).sum(-1)).mean():.4f}")   # |lateral| per episode
            cells = " / ".join(across) + f" ({np.abs((expert * normals).sum(-1)).mean():.4f})"
        print(f"| {seed} | {bimodal_first} of {firsts.shape[0]} | {bimodal} of {p0.shape[0] * p0.shape[1]} | {cells} |",
              flush=True)


# ---- 1c. the detour world: does the policy go round where only one way exists? -------------------------
def sideways(start, actions, goal):
    """Signed distance [N, T] of the path start + cumsum(actions) [N, T, 2] from the straight line start-goal."""
    d = goal - start
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True)
    return ((np.cumsum(actions, 1)) * normal[:, None]).sum(-1)


def part_detour(args):
    """Starts moved off the symmetric line to the coin's side (outside the band: the expert's way is unique);
    success, obstacle hits, and the first chunk's sideways motion against the expert's; then the fit on 512
    fresh training frames whose label swerves more than 0.05 off the straight line within 8 steps."""
    from data import detour
    offsets = (0.0, 0.08, 0.15)
    print(f"\n### The detour world: going round (training seeds {args.seeds}, {args.episodes} episodes per cell)\n")
    print("| seed | start off the line | success [95% CI] | obstacle hits | the expert's success from there | "
          "first chunk's sideways motion after 5 / 8 steps towards the expert's side, median (the expert's) | "
          "the same, abs., after 8 steps |")
    print("|---|---|---|---|---|---|---|")
    fits = []
    for seed in args.seeds:
        model, _ = train_run(args, {}, args.budget, seed)
        if model is None:
            continue
        for off in offsets:
            r = run_eval(model, args.episodes, device=args.device, start_offset=off)
            env = reach2d.Reach2D(world="detour", start_offset=off)
            obs, scenes = [], []
            for s in range(args.episodes):
                obs.append(env.reset(s))
                scenes.append(env.scene)
            expert_ok = detour.expert_succeeds(scenes, [sc["coin"] for sc in scenes], detour.MAX_STEPS).mean()
            with torch.no_grad():
                plan = decode(model, to_batch(obs, args.device), horizon=8, **args.decode)["actions"].cpu().numpy()
            start = np.stack([sc["start"] for sc in scenes])
            goal = np.stack([sc["targets"][sc["goal"]] for sc in scenes])
            coin = np.array([sc["coin"] for sc in scenes])
            obstacle, p, v, moves = np.stack([sc["obstacle"] for sc in scenes]), start.copy(), np.zeros_like(start), []
            for _ in range(8):                                       # the expert's first 8 actions from the same start
                moves.append(reach2d.clip_speed(detour.detour_action(p, v, goal, obstacle, coin)))
                p, v = p + moves[-1], moves[-1]
            side = lambda acts: sideways(start, acts, goal) * coin[:, None]     # towards the expert's side: > 0
            pol, exp = side(plan), side(np.stack(moves, 1))
            print(f"| {seed} | {off:.2f} | {cell(r)} | {r['obstacle']} | {expert_ok:.1%} | {np.median(pol[:, 4]):.3f} / "
                  f"{np.median(pol[:, 7]):.3f} ({np.median(exp[:, 4]):.3f} / {np.median(exp[:, 7]):.3f}) | "
                  f"{np.median(np.abs(pol[:, 7])):.3f} ({np.median(np.abs(exp[:, 7])):.3f}) |", flush=True)
        b = reach2d.training_batch(np.random.default_rng(12345), 512, model.cfg.H_p, world="detour")
        start, goal = b["state"][:, :2].astype(np.float64), b["goal"].astype(np.float64)
        label = sideways(start, b["action"][:, :8].astype(np.float64), goal)
        pick = np.abs(label).max(1) > 0.05
        batch = {"observation.image": torch.from_numpy(b["image"][pick]), "observation.state": torch.from_numpy(b["state"][pick]),
                 "task": [t for t, k in zip(b["task"], pick) if k]}
        with torch.no_grad():
            plan = decode(model, batch, horizon=8, **args.decode)["actions"].cpu().numpy()
        ends = label[pick, 7], sideways(start[pick], plan, goal[pick])[:, 7]
        axis, normal = detour.geometry(b["ground_obstacle"], goal)          # no augmentation: world coordinates
        rel = start - b["ground_obstacle"]
        ahead = ((rel * axis).sum(-1) < 0) & detour.blocked(start, goal, b["ground_obstacle"])
        band = ahead & (np.abs((rel * normal).sum(-1)) <= detour.BAND)      # the coin decides: labels bimodal
        fits.append((seed, pick.mean(), np.median(np.abs(ends[1])), np.median(np.abs(ends[0])),
                     np.mean(np.sign(ends[1]) == np.sign(ends[0])), band.mean()))
    print("\nThe fit on 512 fresh training frames (seed 12345 of the data stream), on those whose label swerves more "
          "than 0.05 off the straight line to the goal within 8 steps:\n")
    print("| seed | share of such frames | planned sideways offset after 8 steps, median abs. (the label's) | on the label's "
          "side | share of all frames in the band, obstacle ahead (the coin decides) |")
    print("|---|---|---|---|---|")
    for seed, share, plan, lab, right, band in fits:
        print(f"| {seed} | {share:.0%} | {plan:.3f} ({lab:.3f}) | {right:.0%} | {band:.1%} |")


# ---- 2. latency and real-time chunking --------------------------------------------------------------
LATENCY_ROWS = [  # (row, train overrides, policy settings)
    ("no RTC: stale obs, execute from index 0", {}, dict(rtc="none")),
    ("naive async: execute from index L", {}, dict(rtc="naive")),
    ("RTC: in-paint the L executed actions", {}, dict(rtc="rtc")),
    ("RTC, frozen as the argmax tokens", {}, dict(rtc="rtc", freeze="tokens")),
    ("RTC + training-time RTC, expert prefixes", {"prefix_frac": 0.3}, dict(rtc="rtc")),
    ("RTC + training-time RTC, corrected prefixes", {"prefix_frac": 0.3, "prefix_noise": 0.02}, dict(rtc="rtc")),
    ("naive + training-time RTC, corrected prefixes", {"prefix_frac": 0.3, "prefix_noise": 0.02}, dict(rtc="naive")),
]


def part_latency(args):
    print(f"\n### Latency and real-time chunking (delay L in environment steps, H_a = {args.latency_H_a}; "
          f"training seeds {args.seeds}, "
          f"{args.episodes} episodes each; pooled success [95% CI] (each seed))\n")
    print("| method | " + " | ".join(f"lat={L}" for L in args.latencies) + " |")
    print("|---|" + "---|" * len(args.latencies))
    results, switches = {}, {}
    for row, over, ev in LATENCY_ROWS:
        if not wanted(args, row) and (row, over, ev) not in LATENCY_ROWS[:3]:
            continue                                          # --rows picks rows (the three baselines always run)
        trained = [(s, train_run(args, over, args.budget, s)[0]) for s in args.seeds]
        models = [m for _, m in trained if m is not None]
        label = row                                           # --reuse_only: name the seeds that exist
        if 0 < len(models) < len(args.seeds):
            label += f" (seeds {[s for s, m in trained if m is not None]})"
        cells = []
        for L in args.latencies:
            rs = [run_eval(m, args.episodes, latency=L, device=args.device, H_a=args.latency_H_a, **ev) for m in models]
            results[row, L] = sum(r["success_rate"] for r in rs) / len(rs) if rs else float("nan")
            switches[row, L] = [(sum(r["side_switches"] for r in rs), sum(r["obstacle"] for r in rs))] if rs else []
            cells.append(pooled(rs) if rs else "not trained")
        print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
    if args.world == "detour":                                # did a new chunk change sides? did it hit?
        print(f"\nSide switches between consecutive chunks / obstacle hits, summed over the seeds' episodes:\n")
        print("| method | " + " | ".join(f"lat={L}" for L in args.latencies) + " |")
        print("|---|" + "---|" * len(args.latencies))
        for row in dict.fromkeys(r for r, _ in switches):
            print(f"| {row} | " + " | ".join(" / ".join(map(str, switches[row, L][0])) if switches[row, L] else "-"
                                             for L in args.latencies) + " |")
    none, naive, rtc = (r[0] for r in LATENCY_ROWS[:3])
    for L in args.latencies:
        cost = results[none, 0] - results[none, L] if 0 in args.latencies else float("nan")
        if cost >= 0.2:
            best = max((k for k in {k for k, _ in results} - {none, naive} if not math.isnan(results[k, L])),
                       key=lambda k: results[k, L])
            print(f"\nlat={L}: stale chunks cost {cost:.1%}; RTC recovers {(results[rtc, L] - results[none, L]) / cost:.0%} "
                  f"of it, naive {(results[naive, L] - results[none, L]) / cost:.0%}; best in-painting row: {best} "
                  f"({(results[best, L] - results[none, L]) / cost:.0%}).")
    if args.plot and len(args.latencies) > 1:
        plot_latency({L: [results[none, L], results[naive, L], results[rtc, L]] for L in args.latencies}, args.plot)
        print(f"\n(plot written to {args.plot})")


def plot_latency(results, path, size=(420, 300)):
    """Success against latency, one line per mode, drawn with Pillow."""
    from PIL import Image, ImageDraw
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    img = Image.new("RGB", size, "white")
    d = ImageDraw.Draw(img)
    x0, y0, x1, y1 = 50, 20, size[0] - 20, size[1] - 40
    d.rectangle([x0, y0, x1, y1], outline="black")
    Ls = sorted(results)
    px = lambda L: x0 + (x1 - x0) * (L - Ls[0]) / max(1, Ls[-1] - Ls[0])
    py = lambda s: y1 - (y1 - y0) * s
    for s in (0, 0.5, 1):
        d.text((8, py(s) - 6), f"{s:.0%}", fill="black")
    for L in Ls:
        d.text((px(L) - 3, y1 + 6), str(L), fill="black")
    d.text(((x0 + x1) // 2 - 40, size[1] - 18), "latency (steps)", fill="black")
    for i, (name, rgb) in enumerate((("no RTC", (200, 40, 40)), ("naive", (230, 150, 0)), ("RTC", (30, 120, 220)))):
        pts = [(px(L), py(results[L][i])) for L in Ls]
        d.line(pts, fill=rgb, width=2)
        d.text((x0 + 8, y1 - 48 + 14 * i), name, fill=rgb)               # legend, bottom left
    img.save(path)



# ---- 2a. where real-time chunking loses: the executed actions against the expert, by position in the chunk ----
def rtc_trace(model, seeds, latency, rtc, device):
    """Closed loop on `seeds` with rtc at `latency`: each executed action's distance to the clean expert's
    action from the same state, by how many steps after its chunk took over it ran, and each episode's end."""
    envs = [reach2d.Reach2D(world=ARGS.world) for _ in seeds]
    obs = [env.reset(int(s)) for env, s in zip(envs, seeds)]
    policy = TBDPolicy(model, H_a=ARGS.latency_H_a, latency=latency, rtc=rtc, **ARGS.decode)
    done = [False] * len(envs)
    err = {}                                                # position in the chunk -> [distances]
    ends = [None] * len(envs)
    t = 0
    while not all(done):
        actions = policy.select_action(to_batch(obs, device)).float().cpu().numpy()
        pos = t % policy.H_a                    # every chunk runs H_a actions: 0 is a new chunk's first
        for i, env in enumerate(envs):
            if done[i]:
                continue
            err.setdefault(pos, []).append(float(np.linalg.norm(actions[i] - env.expert())))
            obs[i], _, term, trunc, info = env.step(actions[i])
            if term or trunc:
                done[i] = True
                ends[i] = "success" if info["is_success"] else "touched" if info["touched_distractor"] else "timeout"
        t += 1
    return err, ends


def part_rtc_diagnosis(args):
    """At each latency, naive switching against RTC on the same checkpoints and seeds: success, how failures
    end, and the executed actions' distance to the expert by position in the chunk (0: the first action of a
    new chunk, after the `latency` actions that ran while it was computed)."""
    models = [m for m in (train_run(args, {}, args.budget, s)[0] for s in args.seeds) if m is not None]
    H = args.latency_H_a
    print(f"\n### Where RTC loses to naive switching ({args.world}, H_a = {H}, training seeds {args.seeds}, "
          f"{args.episodes} episodes each; action error: mean distance to the expert's action, arena units)\n")
    print("| latency | rule | success | timeouts / touched | error at chunk positions " + " ".join(map(str, range(H))) + " |")
    print("|---|---|---|---|---|")
    for L in [L for L in args.latencies if L > 0]:
        for rtc in ("naive", "rtc"):
            errs = {}
            ends = []
            for m in models:
                e, en = rtc_trace(m, list(range(args.episodes)), L, rtc, args.device)
                ends += en
                for k, v in e.items():
                    errs.setdefault(k, []).extend(v)
            row = " ".join(f"{np.mean(errs[k]):.4f}" for k in range(H) if k in errs)
            print(f"| {L} | {rtc} | {ends.count('success') / len(ends):.1%} | {ends.count('timeout')} / "
                  f"{ends.count('touched')} | {row} |", flush=True)


# ---- 3. speed breakdown -----------------------------------------------------------------------------
def part_speed(args):
    model, _ = train_run(args, {}, args.budget)
    env = reach2d.Reach2D()
    obs = to_batch([env.reset(0)], args.device)
    c = model.cfg
    cached, uncached = (lambda obs, **kw: decode(model, obs, **kw)), lambda obs, **kw: decode(model, obs, use_cache=False, **kw)
    steps = [("baseline: all K blocks, no cache", lambda: uncached(obs, horizon=c.H_p)),
             ("+ decode as needed (ceil(H_a/m) blocks)", lambda: uncached(obs, horizon=c.H_a)),
             ("+ prefix KV cache", lambda: cached(obs, horizon=c.H_a))]
    print(f"\n### Inference speed breakdown (batch 1, median of {args.repeats} chunks after warm-up, "
          f"{torch.get_num_threads()} threads, {args.device})\n")
    print("| step | ms/chunk | speed-up vs previous | vs baseline |")
    print("|---|---|---|---|")
    times = []
    with torch.no_grad():
        for name, fn in steps:
            times.append(median_ms(fn, args.repeats))
        if args.compile:
            model.forward = torch.compile(model.forward, dynamic=True)
            steps.append(("+ torch.compile", steps[-1][1]))
            times.append(median_ms(steps[-1][1], args.repeats, warmup=20))
    for i, ((name, _), t) in enumerate(zip(steps, times)):
        prev = f"{times[i - 1] / t:.2f}x" if i else ""
        print(f"| {name} | {t:.2f} | {prev} | {times[0] / t:.2f}x |")
    K, K_exec = c.H_p // c.m, math.ceil(c.H_a / c.m)
    print(f"\nDecode-as-needed: {times[0] / times[1]:.2f}x measured; the pass count alone predicts K/ceil(H_a/m) = "
          f"{K / K_exec:.2f}x.")


def part_step_cost(args):
    """The cost of one training step (data, forward, backward, AdamW) for this round's additions, side by side:
    the configs run in turn, step by step, so the machine's drift hits them alike."""
    from train import to_torch
    base = dict(reach2d.MODEL_OPTIONS, agent_query=False, max_text=10)
    rows = [("previous prompt (max_text=10, no agent query), no augmentation", base, {}),
            ("+ max_text=12", dict(base, max_text=12), {}),
            ("+ agent query (the default prompt)", dict(base, max_text=12, agent_query=True), {}),
            ("+ augmentation and rephrasing (the default recipe)", dict(base, max_text=12, agent_query=True),
             dict(augment_frac=0.5, rephrase_frac=0.5, filler_frac=0.2))]
    if args.quick:
        rows = [(n, dict(c, d_model=32, n_layer=2), d) for n, c, d in rows]
    runs = []
    for name, cfg, data_kw in rows:
        torch.manual_seed(0)
        model = TBDVLA(TBDConfig(**cfg)).to(args.device).train()
        runs.append((name, model, torch.optim.AdamW(model.parameters(), lr=1e-4), data_kw, np.random.default_rng(0), []))
    for i in range(args.repeats + 5):
        for name, model, opt, data_kw, rng, times in runs:
            t0 = time.perf_counter()
            b = reach2d.training_batch(rng, 32, model.cfg.H_p, **data_kw)
            loss = model_loss(model, to_torch(b, args.device))["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i >= 5:                                             # after warm-up
                times.append(time.perf_counter() - t0)
    print(f"\n### The cost of a training step (batch 32, median of {args.repeats} steps, run in turn, "
          f"{torch.get_num_threads()} threads, {args.device})\n")
    print("| configuration | prefix P | ms/step | vs the first row |\n|---|---|---|---|")
    first = statistics.median(runs[0][5])
    for name, model, _, _, _, times in runs:
        print(f"| {name} | {model.P} | {1000 * statistics.median(times):.1f} | {statistics.median(times) / first:.2f}x |")


def default_training_setup(device, seed=0):
    """train.py's default model, optimizer and batch source (fresh Reach2D scenes with its data settings)."""
    import train
    from train import to_torch
    torch.manual_seed(seed)
    model = TBDVLA(TBDConfig.from_dict(reach2d.WORLD_OPTIONS["reach2d"])).to(device).train()
    opt = train.make_optimizer(TBDPolicy(model), None)
    rng = np.random.default_rng(seed)
    kw = dict(noise_frac=train.noise_frac, noise_std=train.noise_std, random_vel_frac=train.random_vel_frac,
              augment_frac=train.augment_frac, rephrase_frac=train.rephrase_frac, filler_frac=train.filler_frac)
    return model, opt, lambda: to_torch(reach2d.training_batch(rng, train.batch_size, model.cfg.H_p, **kw), device)


def timed_step(model, opt, next_batch, loss_fn=None, autocast=None):
    """One training step as train.py runs it, by phase: data, forward (the loss), backward, clip + AdamW (ms)."""
    t = [time.perf_counter()]
    batch = next_batch()
    t.append(time.perf_counter())
    with autocast or torch.autocast("cpu", enabled=False):
        out = (loss_fn or (lambda b: model_loss(model, b)))(batch)
    t.append(time.perf_counter())
    opt.zero_grad(set_to_none=True)
    out["loss"].backward()
    t.append(time.perf_counter())
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    t.append(time.perf_counter())
    return 1000 * np.diff(t)


OP_GROUPS = [("attention (SDPA, forward and backward)", ("scaled_dot_product", "flash_attention")),
             ("matrix multiplies (linear, bmm)", ("mm", "linear", "matmul")),
             ("GELU", ("gelu",)), ("convolution and GroupNorm (vision stem)", ("conv", "group_norm")),
             ("RMSNorm", ("rms_norm",)), ("AdamW and clipping", ("optimizer", "_foreach", "lerp", "addcdiv", "sqrt", "norm")),
             ("element-wise (mul, add, div, sum, pow, fill)", ("mul", "add", "div", "sub", "neg", "sum", "pow", "fill", "where", "exp")),
             ("copies (copy_, cat, clone, dtype casts)", ("copy", "cat", "clone", "contiguous")),
             ("softmax, cross-entropy, log", ("softmax", "nll", "cross_entropy", "log")), ("embedding", ("embedding",))]


def op_group(name):
    """The kind of a profiler op (first matching group of OP_GROUPS, by substring); views and allocations: 'other'."""
    base = name.split("::")[-1].lower()
    return next((group for group, keys in OP_GROUPS if any(k in base for k in keys)), "other (views, allocation, autograd)")


def part_step_profile(args):
    """Where one default training step's time goes: phases (data, forward, backward, optimizer), the forward pass
    by mechanism (module timers), and all ops of forward + backward by kind (torch.profiler, self time)."""
    import tbd_vla
    model, opt, next_batch = default_training_setup(args.device)
    n = 6 if args.quick else args.repeats
    for _ in range(5):                                                   # warm-up
        timed_step(model, opt, next_batch)
    phases = np.array([timed_step(model, opt, next_batch) for _ in range(n)])
    # the forward pass by mechanism: wall time inside each module (and the soft targets and the head)
    spent, starts, handles = {}, {}, []

    def start(name):
        starts[name] = time.perf_counter()

    def stop(name):
        spent[name] = spent.get(name, 0) + time.perf_counter() - starts[name]

    def timer(name, mod):
        handles.extend([mod.register_forward_pre_hook(lambda *_: start(name)), mod.register_forward_hook(lambda *_: stop(name))])

    def timed(name, fn):
        def run(*a, **k):
            start(name)
            out = fn(*a, **k)
            stop(name)
            return out
        return run
    timer("vision stem (conv, GroupNorm)", model.vision)
    timer("token embedding", model.embed)
    for blk in model.blocks:
        timer("attention (qkv, RoPE, SDPA, proj)", blk.attn)
        timer("MLP (GELU)", blk.mlp)
    soft = tbd_vla.soft_bin_targets
    tbd_vla.soft_bin_targets, model.bin_logits = timed("soft targets", soft), timed("head (bin logits)", model.bin_logits)
    for _ in range(n):                                                   # a training step; only the forward is timed
        model_loss(model, next_batch())["loss"].backward()
        opt.zero_grad(set_to_none=True)
    tbd_vla.soft_bin_targets = soft
    del model.bin_logits                                                 # back to the class's method
    for h in handles:
        h.remove()
    print(f"\n### One training step, by phase (default recipe, batch 32, median of {n} steps, "
          f"{torch.get_num_threads()} threads, {args.device})\n")
    med = np.median(phases, 0)
    print("| phase | ms | share |\n|---|---|---|")
    for name, v in zip(("data (training_batch: render, augment, labels)", "forward (the loss)", "backward", "clip + AdamW"), med):
        print(f"| {name} | {v:.1f} | {v / med.sum():.0%} |")
    print(f"| **total** | **{med.sum():.1f}** | |")
    fwd_ms = 1000 * sum(spent.values()) / n
    print(f"\nInside the forward pass (module timers, ms per step, over {n} steps; the rest of the "
          f"{med[1]:.1f} ms is masking, tokenizing the prompt and the loss arithmetic):\n")
    print("| part | ms | share of forward |\n|---|---|---|")
    for name, v in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {1000 * v / n:.1f} | {1000 * v / n / med[1]:.0%} |")
    print(f"| (timed parts together) | {fwd_ms:.1f} | {fwd_ms / med[1]:.0%} |")
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            timed_step(model, opt, next_batch)
    groups = {}
    for e in prof.key_averages():
        if e.key.startswith(("aten::", "Optimizer", "autograd::")):
            g = op_group(e.key)
            groups[g] = [groups.get(g, [0, 0])[0] + e.self_cpu_time_total, groups.get(g, [0, 0])[1] + e.count]
    total = sum(v[0] for v in groups.values())
    print(f"\nAll ops of 5 steps (model and optimizer; data excluded) by kind, torch.profiler self CPU time:\n")
    print("| kind | ms per step | share | calls per step |\n|---|---|---|---|")
    for g, (us, calls) in sorted(groups.items(), key=lambda kv: -kv[1][0]):
        print(f"| {g} | {us / 5000:.1f} | {us / total:.0%} | {calls // 5} |")


def load_module_from(path, name):
    """Import a file as a module of its own (an older tbd_vla.py, to time side by side with this one)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def part_step_speed(args):
    """One default training step in several ways, side by side in one process, in turn step by step (so the
    machine's drift hits them alike), on the same prepared batches (data excluded, timed apart):
    --before=<an older tbd_vla.py> (today's step), this tbd_vla.py eagerly, with 1 thread, with bf16 autocast,
    and with the vision stem and the transformer compiled (torch.compile; its compile time apart)."""
    import contextlib
    model, opt, next_batch = default_training_setup(args.device)
    n = 4 if args.quick else args.repeats
    data_ms = median_ms(next_batch, n, warmup=2)
    batches = [next_batch() for _ in range(4)]
    threads = torch.get_num_threads()
    rows = []                                                        # (name, model, optimizer, step kwargs, context)
    if args.before:
        old = load_module_from(args.before, "tbd_vla_before")
        torch.manual_seed(0)
        m0 = old.TBDVLA(old.TBDConfig.from_dict(reach2d.WORLD_OPTIONS["reach2d"])).to(args.device).train()
        m0.load_state_dict(model.state_dict(), strict=False)              # an older file may lack stats_set
        legacy = "batch" in inspect.signature(m0.loss).parameters             # before the split: loss(batch)
        loss_fn = m0.loss if legacy else (lambda b: model_loss(m0, b))
        rows.append((f"before ({os.path.relpath(args.before)}), eager", m0, torch.optim.AdamW(m0.parameters()),
                     {"loss_fn": loss_fn}, contextlib.nullcontext))
    rows.append(("this tbd_vla.py, eager", model, opt, {}, contextlib.nullcontext))

    @contextlib.contextmanager
    def one_thread():
        torch.set_num_threads(1)
        yield
        torch.set_num_threads(threads)
    if threads > 1:
        rows.append(("this tbd_vla.py, eager, 1 thread", model, opt, {}, one_thread))
    rows.append(("this tbd_vla.py, bf16 autocast", model, opt, {"autocast": torch.autocast("cpu", dtype=torch.bfloat16)}, contextlib.nullcontext))
    eager = model.forward, model.vision.forward
    compiled = torch.compile(model.forward), torch.compile(model.vision.forward)

    @contextlib.contextmanager
    def use_compiled():
        model.forward, model.vision.forward = compiled
        yield
        del model.forward, model.vision.forward                      # back to the class's methods
    if not args.quick:
        t0 = time.perf_counter()
        with use_compiled():
            for i in range(3):
                timed_step(model, opt, lambda: batches[i % 4])
        compile_s = time.perf_counter() - t0
        rows.append((f"this tbd_vla.py, vision stem and transformer compiled ({compile_s:.0f} s to compile)", model, opt, {}, use_compiled))
    times = [[] for _ in rows]
    for i in range(n + 3):
        for (name, m, o, kw, ctx), t in zip(rows, times):
            with ctx():
                t.append(timed_step(m, o, lambda: batches[i % 4], **kw)[1:].sum())
    print(f"\n### One default training step, side by side (batch 32, median of {n} steps after 3 warm-up, run in turn; "
          f"{threads} threads unless said, {args.device}; data apart: {data_ms:.1f} ms per batch)\n")
    print("| step (model only: forward, backward, clip + AdamW) | ms | speed-up over the first row |\n|---|---|---|")
    first = statistics.median(times[0][3:])
    for (name, *_), t in zip(rows, times):
        print(f"| {name} | {statistics.median(t[3:]):.1f} | {first / statistics.median(t[3:]):.2f}x |")


def cached_block_losses(model, obs, x0, xt, masked, target=None):
    """The loss computed the inference way: prefill, then for each block a query pass on the KV cache
    followed by writing the clean block. K separate passes instead of one. target: the soft targets
    [N, K*B, N_b] (default: one-hot on x0)."""
    tok, B = model.tok, model.B
    cache = KVCache(len(model.blocks))
    prefix = model.embed_prefix(*model_inputs(model, obs), goal_label(model, obs))
    anchor = model.embed(torch.full((x0.shape[0], B), tok.MASK))
    idx = list(range(model.P)) + model.slot(0)
    model.forward(torch.cat([prefix, anchor], 1), idx, cache, len(idx))        # prefill: prefix and anchor
    logits = []
    for k in range(model.K):
        h = model.forward(model.embed(xt[:, k * B: (k + 1) * B]), model.slot(k, noisy=True), cache)   # query only
        logits.append(model.bin_logits(h))
        if k + 1 < model.K:                                        # block k enters the cache at slot k+1
            model.forward(model.embed(tok.bin_token(x0[:, k * B: (k + 1) * B])), model.slot(k + 1), cache, B)
    return masked_cross_entropy(torch.cat(logits, 1), x0 if target is None else target, masked)


# ---- 4. cost growth ---------------------------------------------------------------------------------
def part_growth(args):
    print(f"\n### Cost growth: latency per chunk against prefix length (untrained weights, batch 1, median of "
          f"{args.repeats})\n")
    print("| visual tokens V | prefix P | no cache (ms) | KV cache (ms) | cache speed-up |")
    print("|---|---|---|---|---|")
    for size in args.image_sizes:
        torch.manual_seed(0)
        cfg = TBDConfig(image_size=size, **reach2d.MODEL_OPTIONS)
        model = TBDVLA(cfg).eval()
        obs = {"observation.image": torch.randint(0, 256, (1, size, size, 3), dtype=torch.uint8),
               "observation.state": torch.zeros(1, 4), "task": ["reach the red target"]}
        with torch.no_grad():
            t_nc = median_ms(lambda: decode(model, obs, use_cache=False), args.repeats)
            t_c = median_ms(lambda: decode(model, obs), args.repeats)
        print(f"| {model.spans['visual'].stop} | {model.P} | {t_nc:.2f} | {t_c:.2f} | {t_nc / t_c:.2f}x |", flush=True)
    # training: one doubled-layout pass against K separate passes of the inference path, same batch
    from tbd_vla import mask_tokens, normalize, soft_bin_targets, to_bins
    from train import to_torch
    torch.manual_seed(0)
    model = TBDVLA(TBDConfig(**reach2d.MODEL_OPTIONS))
    batch = to_torch(reach2d.training_batch(np.random.default_rng(0), 32, model.cfg.H_p), "cpu")
    N = batch["action"].shape[0]
    u = normalize(batch["action"], model.action_lo, model.action_hi).view(N, -1)
    x0, target = to_bins(u, model.cfg.N_b), soft_bin_targets(u, model.cfg.N_b, model.cfg.target_sigma)
    g = lambda: torch.Generator().manual_seed(3)
    xt, masked = mask_tokens(x0 + model.tok.bin0, model.B, model.tok.MASK, model.cfg.mask_rule, model.cfg.p_full,
                             model.cfg.p_full_first, g())

    def one_pass():
        model.zero_grad()
        loss = model_loss(model, batch, generator=g())["action_loss"]
        loss.backward()
        return loss

    def k_passes():
        model.zero_grad()
        loss = cached_block_losses(model, batch, x0, xt, masked, target)
        loss.backward()
        return loss

    a, b = one_pass().item(), k_passes().item()
    t1, tk = median_ms(one_pass, max(5, args.repeats // 10), 2), median_ms(k_passes, max(5, args.repeats // 10), 2)
    print(f"\nTraining step (forward + backward, batch {N}): doubled layout {t1:.1f} ms (action loss {a:.5f}) against "
          f"{model.K} separate passes {tk:.1f} ms (loss {b:.5f}): {tk / t1:.2f}x.")


# ---- 5. training: the recipe over seeds ------------------------------------------------------------
def eval_both(model, args):
    """Success on the held-out seeds 0.. and on the second held-out block 10000.."""
    return run_eval(model, args.episodes, device=args.device), run_eval(model, args.episodes, device=args.device,
                                                                        seed_offset=10000)


def part_training(args):
    """The default recipe: success against training time for each seed, and the time to 90 / 95 / 98%."""
    runs = [train_run(args, {}, args.budget, seed, curve=True) for seed in args.seeds]
    print(f"\n### Training: success against steps (default config; seeds {args.seeds}; training time excludes the "
          f"evaluations)\n")
    print("| step | " + " | ".join(f"seed {s}: time (s), success [95% CI]" for s in args.seeds) + " |")
    print("|---|" + "---|" * len(args.seeds))
    for i, e0 in enumerate(runs[0][1]):
        cells = []
        for _, curve in runs:
            e = curve[i]
            lo, hi = wilson_interval(round(e["success_rate"] * e["episodes"]), e["episodes"])
            cells.append(f"{e['train_seconds']:.0f}, {e['success_rate']:.1%} [{lo:.0%}, {hi:.0%}]")
        print(f"| {e0['iter']} | " + " | ".join(cells) + " |")
    for target in (0.9, 0.95, 0.98):
        print(f"\n{target:.0%}: " + "; ".join(f"seed {s} {time_to(c, target)}" for s, (_, c) in zip(args.seeds, runs)))


def part_recipe(args):
    """Soft ordinal targets: sigma in bins (0 = one-hot) over seeds, on both held-out blocks."""
    print(f"\n### Soft targets: target_sigma over training seeds {args.seeds} (pooled success [95% CI] (each seed))\n")
    print(f"| target_sigma | {block_headers(args)} | first step at >= 90% / 95% / 98% (each seed) |")
    print("|---|---|---|---|")
    default = TBDConfig.__dataclass_fields__["target_sigma"].default
    for sigma in args.sigmas:
        over = {} if sigma == default else {"target_sigma": sigma}
        runs = [train_run(args, over, args.budget, seed, curve=True) for seed in args.seeds]
        if any(m is None for m, _ in runs):
            print(f"| {sigma} | not trained | not trained | |")
            continue
        evals = [eval_both(m, args) for m, _ in runs]
        times = " ; ".join(" / ".join(time_to(c, t, steps=True) for t in (0.9, 0.95, 0.98)) for _, c in runs)
        print(f"| {sigma}{' (default)' if sigma == default else ''} | {pooled([e[0] for e in evals])} | "
              f"{pooled([e[1] for e in evals])} | {times} |", flush=True)


# ---- 5d. the paper's recipe against this project's departures, one change at a time ------------------------
PAPER_ROWS = [  # (row, train.py overrides, seeds: 'all' or 'first')
    ("the paper's training: per-token t (mask_rule=token), one-hot targets", {"mask_rule": "token", "target_sigma": 0.0}, "all"),
    ("+ the block masking rule only", {"target_sigma": 0.0}, "all"),
    ("+ soft targets only", {"mask_rule": "token"}, "all"),
    ("both: this project's default", {}, "all"),
    ("the default without block 0's extra full masking (p_full_first=0)", {"p_full_first": 0.0}, "all"),
    ("the default without fully masked blocks but block 0's (p_full=0)", {"p_full": 0.0}, "all"),
    ("the paper's prompt (no grounding part), default training",
     {"colour_queries": False, "goal_query": False, "goal_offset": False, "agent_query": False}, "first"),
]


def train_seconds(args, overrides, seed):
    """The training time train.py logged for a run ('trained N steps in Xs'), or None."""
    path = os.path.join(args.runs, run_name(overrides, seed), "train.log")
    lines = [l for l in open(path).read().splitlines() if l.startswith("trained ")] if os.path.exists(path) else []
    return int(lines[-1].split(" in ")[1].split("s")[0]) if lines else None


def part_paper_recipe(args):
    """From the paper's recipe to this project's, one change at a time: both held-out blocks, camera and
    background at level 3, and the training time. Runs train seed by seed (every row's first seed, then the
    next), each printed as it ends, so a partial run is a screen; the table comes last."""
    from data.perturb import Perturbation
    rows = [(n, o, args.seeds if w == "all" else args.seeds[:1]) for n, o, w in PAPER_ROWS if wanted(args, n)]
    cols = [("seeds 0-", {}), ("seeds 10000-", {"seed_offset": 10000}),
            ("camera L3", {"perturb": Perturbation("camera", 3)}), ("background L3", {"perturb": Perturbation("background", 3)})]
    results = {}
    for seed in args.seeds:
        for name, over, seeds in rows:
            if seed not in seeds:
                continue
            model, _ = train_run(args, over, args.budget, seed)
            if model is None:
                continue
            results[name, seed] = [run_eval(model, args.episodes, device=args.device, **kw) for _, kw in cols]
            print(f"  {name}, seed {seed}: " + ", ".join(f"{c} {cell(r)}" for (c, _), r in zip(cols, results[name, seed]))
                  + f"; trained in {train_seconds(args, over, seed)} s", file=sys.stderr, flush=True)
    print(f"\n### The paper's recipe against this project's (Reach2D, {args.episodes} episodes per cell, pooled success "
          f"[95% CI] (each seed); training seeds {args.seeds})\n")
    print("| recipe | seeds | seeds 0-199 | seeds 10000-10199 | camera level 3 | background level 3 | training s (each seed) |")
    print("|---|---|---|---|---|---|---|")
    for name, over, seeds in rows:
        have = [s for s in seeds if (name, s) in results]
        if not have:
            print(f"| {name} | {seeds} | not trained | | | | |")
            continue
        cells = [pooled([results[name, s][i] for s in have]) for i in range(len(cols))]
        times = " / ".join(str(train_seconds(args, over, s)) for s in have)
        print(f"| {name} | {', '.join(map(str, have))} | " + " | ".join(cells) + f" | {times} |", flush=True)


VARIANTS = [("default", {}, {}), ("--n_layer=4", {"n_layer": 4}, {}), ("--d_model=96", {"d_model": 96}, {}),
            ("--m=16", {"m": 16}, {}), ("--n_d=1 (inference only)", {}, dict(n_d=1)),
            ("--batch_size=64", {"batch_size": 64}, {}), ("--goal_offset=False (no computed offset, so no agent query)", {"goal_offset": False, "agent_query": False}, {})]


def part_variants(args):
    """The changes a reader will try first, each at the default budget."""
    print(f"\n### The recipe under changes (default budget; seeds {args.variant_seeds}; pooled success [95% CI] (each seed))\n")
    print(f"| change | {block_headers(args)} |")
    print("|---|---|---|")
    for name, over, ev in VARIANTS:
        models = [m for m in (train_run(args, over, args.budget, seed)[0] for seed in args.variant_seeds) if m]
        if len(models) < len(args.variant_seeds):
            print(f"| {name} | not trained | not trained |")
            continue
        r0 = [run_eval(m, args.episodes, device=args.device, **ev) for m in models]
        r2 = [run_eval(m, args.episodes, device=args.device, seed_offset=10000, **ev) for m in models]
        print(f"| {name} | {pooled(r0)} | {pooled(r2)} |", flush=True)


# ---- 5b. the block chain, open loop -------------------------------------------------------------------
def part_chain(args):
    """Per-block error with each block conditioned on the true previous blocks or on the model's own, and
    how much a frozen prefix makes the rest of the chunk ignore the observation."""
    from train import to_torch
    from tbd_vla import normalize, to_bins
    model, _ = train_run(args, {}, args.budget, args.seeds[0])
    c, n = model.cfg, args.chain_frames
    b = to_torch(reach2d.training_batch(np.random.default_rng(2024), n, c.H_p), args.device)   # unseen scenes
    obs = {k: b[k] for k in ("observation.image", "observation.state", "task")}
    label, x0 = b["action"], to_bins(normalize(b["action"], model.action_lo, model.action_hi), c.N_b).flatten(1)
    err = lambda a, t: (a - label[:, t]).norm(dim=-1).mean().item()          # mean distance, arena units
    with torch.no_grad():
        own = decode(model, obs, horizon=c.H_p)["actions"]
        print(f"\n### The block chain, open loop ({n} unseen training-distribution frames, seed {args.seeds[0]}; mean "
              f"action error, arena units; one action bin is {(model.action_hi - model.action_lo).max().item() / c.N_b:.4f})\n")
        print("| block | timesteps | own previous blocks | true previous blocks |")
        print("|---|---|---|---|")
        for k in range(c.H_p // c.m):
            t = slice(k * c.m, (k + 1) * c.m)
            true_ctx = decode(model, obs, horizon=(k + 1) * c.m, frozen=x0[:, : k * model.B] if k else None)
            print(f"| {k} | {k * c.m}-{(k + 1) * c.m - 1} | {err(own[:, t], t):.4f} | {err(true_ctx['actions'][:, t], t):.4f} |")
        print("\nSwap the observation for another scene's, keep the frozen prefix (the true first L actions): how far "
              "do the next H_a actions move, against the move with nothing frozen?\n")
        print("| lat frozen | move with prefix | move without prefix | ratio | error with prefix |")
        print("|---|---|---|---|---|")
        other = {k: (v[-1:] + v[:-1] if isinstance(v, list) else torch.roll(v, 1, 0)) for k, v in obs.items()}   # another scene each
        for L in [L for L in args.latencies if L > 0]:
            t = slice(L, L + c.H_a)
            run = lambda o, fz: decode(model, o, horizon=L + c.H_a, frozen=fz)["actions"][:, t]
            a, a_sw = run(obs, x0[:, : L * c.D_a]), run(other, x0[:, : L * c.D_a])
            f, f_sw = run(obs, None), run(other, None)
            moved, free = (a - a_sw).norm(dim=-1).mean().item(), (f - f_sw).norm(dim=-1).mean().item()
            print(f"| {L} | {moved:.4f} | {free:.4f} | {moved / free:.2f} | {err(a, t):.4f} |")


# ---- 6. robustness (LIBERO-Plus style) -------------------------------------------------------------
def part_robustness(args):
    from data.perturb import TYPES, Perturbation
    models = [train_run(args, {}, args.budget, s)[0] for s in args.seeds]
    print(f"\n### Robustness: success under evaluation-time perturbations, seeds {args.seeds} pooled (trained on "
          f"the clean world, with training-time augmentation)\n")
    print("| perturbation | " + " | ".join(f"level {lv}" for lv in args.levels) + " |")
    print("|---|" + "---|" * len(args.levels))
    clean = pooled([run_eval(m, args.episodes, device=args.device) for m in models])
    for kind in TYPES:
        cells = [clean if lv == 0 else pooled([run_eval(m, args.episodes, device=args.device, perturb=Perturbation(kind, lv))
                                                for m in models]) for lv in args.levels]
        print(f"| {kind} | " + " | ".join(cells) + " |", flush=True)


def part_demos(args):
    """Training on recorded demonstrations (train.py --dataset): success against the number of episodes,
    and the step at which the goal answer forms (the log's 'goal miss' first at or below 5%)."""
    from data.episodes import build_reach2d
    print("\n### Recorded demonstrations: success against the number of episodes (`--dataset`)\n")
    print(f"| episodes | frames | repoint_frac | {block_headers(args)} | goal answer formed at step (each seed) |"
          "\n|---|---|---|---|---|---|")
    fracs = [None] + [0.0] * ("no_repoint" in args.rows)          # None: train.py's default
    for count in args.demo_counts:
        path = os.path.join(args.runs, f"demos{count}.npz")
        if not os.path.exists(path):
            build_reach2d(path, episodes=count)
        with np.load(path) as z:                               # reads one key, not the whole file
            frames = len(z["episode_index"])
        for frac in fracs:
            over = {"dataset": path, **({} if frac is None else {"repoint_frac": frac})}
            runs = [train_run(args, over, args.budget, s) for s in args.seeds]
            r = [pooled([run_eval(m, args.episodes, device=args.device, seed_offset=o) for m, _ in runs])
                 for o in (0, 10000)]
            formed = " / ".join(formed_at(os.path.join(args.runs, run_name(over, s), "train.log")) for s in args.seeds)
            frac_text = "default" if frac is None else frac
            print(f"| {count} | {frames} | {frac_text} | {r[0]} | {r[1]} | {formed} |", flush=True)


def formed_at(log_path, miss=0.05):
    """The first logged step whose goal miss (train.py's grounding probe) is at or below `miss`."""
    for line in open(log_path):
        if "goal miss" in line:
            step = int(line.split()[1].split("/")[0])
            if float(line.split("goal miss ")[1].split("%")[0]) <= 100 * miss:
                return str(step)
    return "never"


ARGS = None                                   # the parsed arguments (run_eval reads the world from them)
DETOUR_ONLY = ("detour",)              # parts that need the obstacle
PARTS = {"design": part_design, "decoders": part_decoders, "modes": part_modes, "detour": part_detour, "latency": part_latency, "speed": part_speed, "growth": part_growth,
         "training": part_training, "recipe": part_recipe, "variants": part_variants, "chain": part_chain,
         "robustness": part_robustness, "demos": part_demos, "step_cost": part_step_cost,
         "step_profile": part_step_profile, "step_speed": part_step_speed, "paper_recipe": part_paper_recipe,
         "rtc_diagnosis": part_rtc_diagnosis}


def parse_decode(ap, text):
    """'key=value,...' -> {key: value} over tbd_vla.DECODE_KEYS (values are Python literals or bare words)."""
    from tbd_vla import DECODE_KEYS
    out = {}
    for item in filter(None, text.split(",")):
        key, _, val = item.partition("=")
        if key not in DECODE_KEYS or not val:
            ap.error(f"--decode: {item!r} is not key=value with a key from {', '.join(DECODE_KEYS)}")
        try:
            out[key] = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            out[key] = val
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default=",".join(PARTS), help=f"comma-separated, from {', '.join(PARTS)}")
    ap.add_argument("--quick", action="store_true", help="a smoke run of every part: tiny models, 2 training steps, 3 episodes")
    ap.add_argument("--runs", default="runs", help="folder of the checkpoints bench trains and reuses")
    ap.add_argument("--retrain", action="store_true", help="train again even when a checkpoint exists")
    ap.add_argument("--reuse_only", action="store_true", help="train nothing: rows without checkpoints say so")
    ap.add_argument("--rows", default="", help="design, decoders and latency parts: only the rows whose name contains one of these "
                    "comma-separated strings (latency: and the baselines); demos: 'no_repoint' adds repoint_frac=0 rows")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--latency_H_a", type=int, default=8, help="latency part: steps executed per chunk, whatever the "
                    "checkpoint's H_a (a delay L needs L <= H_a; the paper's 8 lets the table go to L = 8)")
    ap.add_argument("--latencies", default=None, help="(default 0,1,2,4,6,8; --quick: 0,4) latency part: the delays L")
    ap.add_argument("--plot", default="docs/latency.png", help="where to draw success against latency ('' = no plot)")
    ap.add_argument("--before", default="", help="step_speed part: an older tbd_vla.py to time side by side")
    ap.add_argument("--compile", action="store_true", help="add a torch.compile row to the speed breakdown")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--train_args", default="", help="extra train.py flags for every run, e.g. '--max_iters=500'")
    ap.add_argument("--seeds", default=None, help="(default 0,1,2; --quick: 0) training seeds for the design, decoders, modes, detour, latency, training, recipe and demos parts")
    ap.add_argument("--variant_seeds", default="0", help="training seeds for the variants part")
    ap.add_argument("--demo_counts", default=None,
                    help="(default 500,1000,2000,4000; --quick: 4) demos part: episode counts, each trained on every --seeds")
    ap.add_argument("--world", choices=reach2d.WORLDS, default="reach2d", help="the world every part trains and runs on")
    ap.add_argument("--decode", default="", help="decoding options for every evaluation, e.g. 'temperature=1.0,decoding=mode'")
    args = ap.parse_args(argv)
    args.decode = parse_decode(ap, args.decode)
    args.device = pick_device(args.device)
    global ARGS
    ARGS = args
    unknown = set(args.part.split(",")) - set(PARTS)
    if unknown:
        ap.error(f"unknown part(s) {sorted(unknown)}; choose from {', '.join(PARTS)}")
    if args.quick:                            # a smoke run of every part: tiny models, a few steps, a few episodes
        args.episodes = args.episodes or 3
        args.budget = ["--max_iters=2", "--batch_size=4", "--stats_samples=32", "--d_model=32", "--n_layer=2"]
        args.repeats, args.image_sizes, args.eval_interval, args.latencies = 3, [32], 1, args.latencies or "0,4"
        args.levels, args.sigmas, args.chain_frames = [0, 5], [0.0, 1.0], 8
        args.seeds, args.demo_counts = args.seeds or "0", args.demo_counts or "4"
    else:
        args.episodes = args.episodes or 200
        args.budget = []
        args.seeds, args.demo_counts = args.seeds or "0,1,2", args.demo_counts or "500,1000,2000,4000"
        args.repeats, args.image_sizes, args.eval_interval = 100, [32, 64, 96, 128], 500
        args.latencies = args.latencies or "0,1,2,4,6,8"
        args.levels, args.sigmas, args.chain_frames = [0, 1, 2, 3, 4, 5], [0.0, 0.5, 1.0, 2.0], 512
    args.budget = args.budget + args.train_args.split()
    args.latencies = [int(x) for x in args.latencies.split(",")]
    args.seeds, args.variant_seeds, args.demo_counts = ([int(x) for x in a.split(",")] for a in
                                                        (args.seeds, args.variant_seeds, args.demo_counts))
    print(f"bench: {torch.get_num_threads()} threads, device {args.device}, {args.episodes} episodes per cell")
    for p in args.part.split(","):
        if p in DETOUR_ONLY and args.world != "detour":
            print(f"\n(part {p}: detour world only; run it with --world=detour)")
            continue
        t0 = time.time()
        PARTS[p](args)
        print(f"  part {p}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
