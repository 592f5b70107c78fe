"""Reproduce the paper's analyses on the toy world, and this project's own; prints markdown tables.

    python experiments/bench.py --part=design,latency   # some parts; each trains what it needs into --runs
    python experiments/bench.py --quick     # a smoke run of every part (tiny models, 2 steps, 3 episodes)

Parts: design, decoders, latency, training, robustness (the paper's analyses); modes, detour (the detour
world's, with --world=detour), rtc_diagnosis (bench_rtc.py), paper_recipe, demos (this project's); speed,
growth and step_speed (timings, in bench_speed.py). The latency part also measures continuity at chunk
boundaries. Every success rate is over the same held-out episode seeds (0..episodes-1; the latency part's
from --seed_offset), with its 95% Wilson interval. Checkpoints are trained
with train.py into --runs, and reused when they exist unless --retrain.
"""
import ast
import json
import math
import os
import statistics
import subprocess
import sys
import time
import types

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)                   # the project: train.py runs there, its modules come from there
sys.path[:0] = [p for p in (ROOT, HERE) if p not in sys.path]

import bench_rtc  # noqa: E402
import bench_speed  # noqa: E402
import sample  # noqa: E402
from bench_speed import GROUNDING, decode, grounding_of  # noqa: E402
from data import reach2d  # noqa: E402
from policy import DECODE_OPTIONS  # noqa: E402
from sample import load_checkpoint, pick_device, to_batch, wilson_interval  # noqa: E402
from tbd_variants import DEFAULTS, mode_expectation  # noqa: E402
from tbd_vla import TBDConfig, denormalize, expectation_decode  # noqa: E402


def world_of(args):
    """The --world override a run's name carries (none for Reach2D)."""
    return {"world": args.world} if args.world != "reach2d" else {}


def run_name(overrides, seed):
    """runs/<overrides>_seed<S>: a run trained for one part serves the others (a file by its name)."""
    short = lambda k, v: os.path.splitext(os.path.basename(v))[0] if k == "dataset" else v
    tag = "_".join(f"{k}{short(k, v)}" for k, v in overrides.items()) or "default"
    return f"{tag}_seed{seed}"


def train_run(args, overrides, budget, seed=0, curve=False):
    """Train (or reuse) runs/<run_name>/ckpt.pt with train.py; returns (model, its training curve).

    With curve=True the run evaluates every --eval_interval steps on the held-out episodes and the log is
    kept in the run's folder as train.log; the curve is the list of its EVAL lines (empty if none)."""
    overrides = {**world_of(args), **overrides}
    out = os.path.join(args.runs, run_name(overrides, seed))
    ckpt, log_path = os.path.join(out, "ckpt.pt"), os.path.join(out, "train.log")
    if args.reuse_only and not os.path.exists(ckpt):
        return None, []                                       # reported as "not trained" by the caller
    if not os.path.exists(ckpt) or args.retrain or (curve and not os.path.exists(log_path)):
        curve_evals = [f"--eval_interval={args.eval_interval}", f"--eval_episodes={args.episodes}"]
        evals = curve_evals + ["--eval_block2=-1"] if curve else ["--eval_episodes=0"]
        cmd = [sys.executable, "train.py", f"--out_dir={out}", f"--seed={seed}", *evals, *budget,
               *(f"--{k}={v}" for k, v in overrides.items())]
        print(f"  training: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        log = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
        with open(log_path, "w") as f:
            f.write(log)
    model, grounding, _ = load_checkpoint(ckpt, args.device)
    GROUNDING[model] = grounding
    lines = open(log_path).read().splitlines() if os.path.exists(log_path) else []
    return model.eval(), [json.loads(l.split("EVAL ", 1)[1]) for l in lines if l.startswith("EVAL ")]


def evaluate(args, model, **kw):
    """sample.run_eval of --episodes episodes on --world with --decode's options (a row's own win)."""
    # --quick: a smoke figure for the latency, not a timing, and episodes of two chunks
    kw = {"latency_repeats": args.repeats // 2, "max_steps": 9 if args.quick else None, **kw}
    return sample.run_eval(model, args.episodes, device=args.device, world=args.world,
                           grounding=grounding_of(model), **{**args.decode, **kw})


def pooled(results):
    """Success pooled over the seeds' episodes, with its Wilson interval, and each seed's own rate."""
    wins = sum(round(r["success_rate"] * r["episodes"]) for r in results)
    n = sum(r["episodes"] for r in results)
    lo, hi = wilson_interval(wins, n)
    each = " / ".join(f"{100 * r['success_rate']:.1f}" for r in results)
    return f"{wins / n:.1%} [{lo:.0%}, {hi:.0%}] ({each})"


def time_to(curve, target):
    """The first evaluation at or above target: its training time and step."""
    hit = next((e for e in curve if e["success_rate"] >= target), None)
    return "not reached" if hit is None else f"{hit['train_seconds']:.0f} s (step {hit['iter']})"


def block_headers(args):
    """The two held-out blocks' column headers, for the episode count in use."""
    return f"seeds 0-{args.episodes - 1} | seeds 10000-{10000 + args.episodes - 1}"


def cell(r):
    return f"{r['success_rate']:.1%} [{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}]"


# ---- 1. design choices ------------------------------------------------------------------------------
def design_rows():
    """(row name, the decoder it stands for, block size m (one trained model per m and seed), eval settings).
    Every row names its decoding rule, so that its label holds on both worlds (their default rules
    differ); B = m * D_a tokens per block, so n_d = B commits one token per denoising step."""
    stands_for = {(1, 1): "temporally autoregressive, one timestep per block",
                  (1, 2): "the same, token by token",
                  (4, 8): "token by token in a block (autoregressive token VLAs)",
                  (16, 1): "one-shot parallel decoding (OpenVLA-OFT)",
                  (16, 2): "discrete diffusion over the whole chunk (Discrete Diffusion VLA)",
                  (16, 32): "the whole chunk token by token"}
    notes = {(4, 2, "expectation"): " (the paper's rule, the Reach2D default)",
             (4, 8, "argmax"): " (the detour default)"}
    rows = []
    for m, steps in ((1, (1, 2)), (4, (1, 2, 8)), (16, (1, 2, 32))):
        for n_d in steps:
            for rule in ("expectation", "argmax"):
                name = f"m={m}, n_d={'B=' if n_d == m * TBDConfig.D_a else ''}{n_d}, {rule}"
                peer = stands_for.get((m, n_d), "") if rule == "expectation" else ""
                rows.append((name + notes.get((m, n_d, rule), ""), peer, m, dict(n_d=n_d, decoding=rule)))
    local = "the expectation over the bins within 3 of the argmax"
    rows.append(("m=4, n_d=2, mode-local expectation", local, 4, dict(n_d=2, decoding="mode")))
    return rows + [("m=16, n_d=1, mode-local expectation", "", 16, dict(n_d=1, decoding="mode"))]


DESIGN_ROWS = design_rows()


def design_overrides(world, m):
    """train.py options for the design table's block size m: none for the default m = 4; a world whose default
    n_d exceeds the B = m * D_a tokens of a smaller block (the detour world's n_d = 8 at m = 1) trains with
    n_d = B, which training does not read (only its evaluation does)."""
    if m == TBDConfig.m:
        return {}
    n_d = reach2d.WORLD_OPTIONS[world].get("n_d", TBDConfig.n_d)
    return {"m": m, **({"n_d": m * TBDConfig.D_a} if n_d > m * TBDConfig.D_a else {})}


def part_design(args):
    print(f"\n### Design choices (world {args.world}; training seeds {args.seeds}, {args.episodes} episodes "
          "each; success pooled over the seeds [95% CI] (each seed))\n")
    print(f"| configuration | stands for | {block_headers(args)} | "
          "obstacle hits | distractor hits | passes/chunk (counted) | ceil(H_a/m)*n_d | "
          "latency/chunk (ms, median over seeds) |")
    print("|---|---|---|---|---|---|---|---|---|")
    models, have = {}, {}
    for name, peer, m, ev in filter(lambda r: wanted(args, r[0]), DESIGN_ROWS):
        if m not in models:
            over = design_overrides(args.world, m)
            trained = [train_run(args, over, args.budget, s)[0] for s in args.seeds]
            models[m] = [x for x in trained if x is not None]
            # --reuse_only: say which exist
            have[m] = [s for s, x in zip(args.seeds, trained) if x is not None]
        if not models[m]:
            print(f"| {name} | {peer} | not trained | | | | | | |", flush=True)
            continue
        name += f" (seeds {have[m]})" if len(have[m]) < len(args.seeds) else ""
        rs = [evaluate(args, x, **ev) for x in models[m]]
        rs2 = [evaluate(args, x, seed_offset=10000, **ev) for x in models[m]]
        n_d, c = ev.get("n_d", models[m][0].cfg.n_d), models[m][0].cfg
        # on block 1 / block 2
        hits = lambda key: f"{sum(r[key] for r in rs)} / {sum(r[key] for r in rs2)}"
        print(f"| {name} | {peer} | {pooled(rs)} | {pooled(rs2)} | {hits('obstacle')} | {hits('touched')} | "
              f"{statistics.mean(r['forward_passes_per_chunk'] for r in rs):.2f} | "
              f"{math.ceil(c.H_a / c.m) * n_d} | "
              f"{statistics.median(r['latency_ms_median'] for r in rs):.1f} |", flush=True)


# ---- 1a. decoders side by side on the same checkpoints ----------------------------------------------------
def decoder(decoding, n_d, temperature=0.0, **kw):
    return dict(decoding=decoding, temperature=temperature, n_d=n_d, **kw)


# (row, decoding options): the paper's rule, its ablation, and the rules that commit to one way
DECODER_ROWS = [
    ("expectation, n_d=1 (one shot)", decoder("expectation", 1)),
    ("argmax, n_d=1 (one shot)", decoder("argmax", 1)),
    ("expectation, n_d=2 (paper)", decoder("expectation", 2)), ("argmax, n_d=2", decoder("argmax", 2)),
    ("mode-local, n_d=2", decoder("mode", 2)),
    ("sampled (T=1), expectation, n_d=2", decoder("expectation", 2, 1.0)),
    ("sampled (T=1), the committed bin, n_d=2", decoder("argmax", 2, 1.0)),
    ("sampled (T=1), mode-local, n_d=2", decoder("mode", 2, 1.0)),
    ("sampled (T=0.5), mode-local, n_d=2", decoder("mode", 2, 0.5)),
    ("expectation, n_d=4", decoder("expectation", 4)), ("argmax, n_d=4", decoder("argmax", 4)),
    ("expectation, n_d=8 (token by token)", decoder("expectation", 8)),
    ("argmax, n_d=8 (token by token)", decoder("argmax", 8)),
    ("sampled (T=1), mode-local, n_d=8", decoder("mode", 8, 1.0)),
    # how many steps a chunk executes before the policy re-plans (the detour default H_a = m = 4: one block)
    ("expectation, n_d=2 (paper), H_a=8 (two blocks a chunk)", decoder("expectation", 2, H_a=8)),
    ("expectation, n_d=2 (paper), H_a=2 (half a block)", decoder("expectation", 2, H_a=2)),
    ("argmax, n_d=8 (token by token), H_a=8 (two blocks a chunk)", decoder("argmax", 8, H_a=8)),
    ("argmax, n_d=8 (token by token), H_a=2 (half a block)", decoder("argmax", 8, H_a=2)),
]


def wanted(args, row):
    """--rows: keep a row whose name contains any of the comma-separated strings ('' keeps every row)."""
    return not args.rows or any(k in row for k in args.rows.split(","))


def part_decoders(args):
    """Every decoding rule on the same default checkpoints (one per training seed), both held-out blocks."""
    print(f"\n### Decoders side by side (world {args.world}; the default checkpoints of training seeds "
          f"{args.seeds}, {args.episodes} episodes per block, the checkpoint's H_a unless a row says; "
          "pooled success [95% CI] (each seed))\n")
    print(f"| decoder | {block_headers(args)} | obstacle hits | side switches | passes/chunk |")
    print("|---|---|---|---|---|---|")
    models = [m for m in (train_run(args, {}, args.budget, s)[0] for s in args.seeds) if m is not None]
    for name, ev in filter(lambda r: wanted(args, r[0]), DECODER_ROWS):
        rs = [evaluate(args, m, **ev) for m in models]
        rs2 = [evaluate(args, m, seed_offset=10000, **ev) for m in models]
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
    print(f"\n### Expectation decoding under two modes (world {args.world}, m=4, training seeds "
          f"{args.seeds}; the first "
          f"chunk of episodes 0-{args.episodes - 1}, where the start lies on the symmetric line)\n")
    print("| seed | bimodal among the tokens committed by block 0's first pass | bimodal among the tokens of "
          "timestep 0 | "
          "mean abs. first action across the symmetric line: expectation / mode-local / argmax "
          "(the expert's) |")
    print("|---|---|---|---|")
    env = reach2d.Reach2D(world=args.world)
    obs, scenes = [], []
    for s in range(args.episodes):                            # the same first observations for every seed
        obs.append(env.reset(s))
        scenes.append(env.scene)
    if args.world == "detour":
        normals = np.stack([detour.geometry(s["obstacle"], s["targets"][s["goal"]])[1] for s in scenes])
        expert = np.stack([detour.detour_action(s["start"], np.zeros(2), s["targets"][s["goal"]],
                                                s["obstacle"], s["coin"])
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
            for window in (None, DEFAULTS["mode_window"], 0):
                c = model.centres.cpu()
                u0 = expectation_decode(p0, c) if window is None else mode_expectation(p0, c, window)
                a0 = denormalize(u0, model.action_lo.cpu(), model.action_hi.cpu())  # |lateral| per episode:
                across.append(f"{np.abs((a0.numpy() * normals).sum(-1)).mean():.4f}")
            cells = " / ".join(across) + f" ({np.abs((expert * normals).sum(-1)).mean():.4f})"
        print(f"| {seed} | {bimodal_first} of {firsts.shape[0]} | {bimodal} of {p0.shape[0] * p0.shape[1]} | "
              f"{cells} |", flush=True)


# ---- 1c. the detour world: does the policy go round where only one way exists? -------------------------
def sideways(start, actions, goal):
    """Signed distance [N, T] of the path start + cumsum(actions) [N, T, 2] from the line start-goal."""
    d = goal - start
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True)
    return ((np.cumsum(actions, 1)) * normal[:, None]).sum(-1)


def part_detour(args):
    """Starts moved off the symmetric line to the coin's side (outside the band: the expert's way is unique);
    success, obstacle hits, and the first chunk's sideways motion against the expert's; then the fit on 512
    fresh training frames whose label swerves more than 0.05 off the straight line within 8 steps."""
    from data import detour
    offsets = (0.0, 0.08, 0.15)
    print(f"\n### The detour world: going round (training seeds {args.seeds}, {args.episodes} episodes "
          "per cell)\n\n| seed | start off the line | success [95% CI] | obstacle hits | the expert's "
          "success from there | first chunk's sideways motion after 5 / 8 steps towards the expert's side, "
          "median (the expert's) | the same, abs., after 8 steps |")
    print("|---|---|---|---|---|---|---|")
    fits = []
    for seed in args.seeds:
        model, _ = train_run(args, {}, args.budget, seed)
        if model is None:
            continue
        for off in offsets:
            r = evaluate(args, model, start_offset=off)
            env = reach2d.Reach2D(world="detour", start_offset=off)
            obs, scenes = [], []
            for s in range(args.episodes):
                obs.append(env.reset(s))
                scenes.append(env.scene)
            expert_ok = detour.expert_succeeds(scenes, [sc["coin"] for sc in scenes], detour.MAX_STEPS).mean()
            with torch.no_grad():
                plan = decode(model, to_batch(obs, args.device), horizon=8,
                              **args.decode)["actions"].cpu().numpy()
            start = np.stack([sc["start"] for sc in scenes])
            goal = np.stack([sc["targets"][sc["goal"]] for sc in scenes])
            coin = np.array([sc["coin"] for sc in scenes])
            obstacle = np.stack([sc["obstacle"] for sc in scenes])
            p = start.copy()
            v = np.zeros_like(start)
            moves = []
            # the expert's first 8 actions from the same start
            for _ in range(8):
                moves.append(reach2d.clip_speed(detour.detour_action(p, v, goal, obstacle, coin)))
                p, v = p + moves[-1], moves[-1]
            # towards the expert's side: > 0
            side = lambda acts: sideways(start, acts, goal) * coin[:, None]
            pol, exp = side(plan), side(np.stack(moves, 1))
            print(f"| {seed} | {off:.2f} | {cell(r)} | {r['obstacle']} | {expert_ok:.1%} | "
                  f"{np.median(pol[:, 4]):.3f} / "
                  f"{np.median(pol[:, 7]):.3f} ({np.median(exp[:, 4]):.3f} / {np.median(exp[:, 7]):.3f}) | "
                  f"{np.median(np.abs(pol[:, 7])):.3f} ({np.median(np.abs(exp[:, 7])):.3f}) |", flush=True)
        b = reach2d.training_batch(np.random.default_rng(12345), 512, model.cfg.H_p, world="detour")
        start, goal = b["observation.state"][:, :2].astype(np.float64), b["goal"].astype(np.float64)
        label = sideways(start, b["action"][:, :8].astype(np.float64), goal)
        pick = np.abs(label).max(1) > 0.05
        batch = {"observation.image": torch.from_numpy(b["observation.image"][pick]),
                 "observation.state": torch.from_numpy(b["observation.state"][pick]),
                 "task": [t for t, k in zip(b["task"], pick) if k]}
        with torch.no_grad():
            plan = decode(model, batch, horizon=8, **args.decode)["actions"].cpu().numpy()
        ends = label[pick, 7], sideways(start[pick], plan, goal[pick])[:, 7]
        # no augmentation: world coordinates
        axis, normal = detour.geometry(b["ground.obstacle"], goal)
        rel = start - b["ground.obstacle"]
        ahead = ((rel * axis).sum(-1) < 0) & detour.blocked(start, goal, b["ground.obstacle"])
        band = ahead & (np.abs((rel * normal).sum(-1)) <= detour.BAND)      # the coin decides: labels bimodal
        fits.append((seed, pick.mean(), np.median(np.abs(ends[1])), np.median(np.abs(ends[0])),
                     np.mean(np.sign(ends[1]) == np.sign(ends[0])), band.mean()))
    print("\nThe fit on 512 fresh training frames (seed 12345 of the data stream), on those whose label "
          "swerves more than 0.05 off the straight line to the goal within 8 steps:\n")
    print("| seed | share of such frames | planned sideways offset after 8 steps, median abs. (the label's) "
          "| on the label's side | share of all frames in the band, obstacle ahead (the coin decides) |")
    print("|---|---|---|---|---|")
    for seed, share, plan, lab, right, band in fits:
        print(f"| {seed} | {share:.0%} | {plan:.3f} ({lab:.3f}) | {right:.0%} | {band:.1%} |")


# ---- 2. latency and real-time chunking --------------------------------------------------------------
LATENCY_ROWS = [  # (row, train overrides, policy settings)
    ("no RTC: stale obs, execute from index 0", {}, dict(rtc="none")),
    ("naive async: execute from index L", {}, dict(rtc="naive")),
    ("RTC: in-paint the L executed actions", {}, dict(rtc="rtc")),
    ("RTC, frozen as the argmax tokens", {}, dict(rtc="rtc", freeze="tokens")),
    ("RTC, soft: the frozen steps a prior of 4 bins", {}, dict(rtc="rtc", soft=(8, 4.0))),
    ("RTC, soft: the frozen steps a prior of 8 bins", {}, dict(rtc="rtc", soft=(8, 8.0))),
    ("RTC, soft: the frozen steps a prior of 16 bins", {}, dict(rtc="rtc", soft=(8, 16.0))),
    ("RTC + training-time RTC, expert prefixes", {"prefix_frac": 0.3}, dict(rtc="rtc")),
    ("RTC + training-time RTC, corrected prefixes", {"prefix_frac": 0.3, "prefix_noise": 0.02},
     dict(rtc="rtc")),
    ("naive + training-time RTC, corrected prefixes", {"prefix_frac": 0.3, "prefix_noise": 0.02},
     dict(rtc="naive")),
]


def part_latency(args):
    """Success per rule and delay L; then continuity at chunk boundaries (sample.boundary_continuity: what
    RTC promises a robot, Black et al.) and, on the detour world, side switches and obstacle hits."""
    first = args.seed_offset                                     # 10000: the second held-out block
    print(f"\n### Latency and real-time chunking (delay L in environment steps, H_a = {args.latency_H_a}; "
          f"training seeds {args.seeds}, {args.episodes} episodes each on seeds {first}-"
          f"{first + args.episodes - 1}; pooled success [95% CI] (each seed))\n")
    header = "| method | " + " | ".join(f"lat={L}" for L in args.latencies) + " |\n|---|"
    header += "---|" * len(args.latencies)
    print(header)
    results = {}
    extra = {}                                   # (table, row, L) -> cell of the tables after the first
    for row, over, ev in LATENCY_ROWS:
        if not wanted(args, row) and (row, over, ev) not in LATENCY_ROWS[:3]:
            continue                                      # --rows picks rows; the three baselines always run
        trained = [(s, train_run(args, over, args.budget, s)[0]) for s in args.seeds]
        models = [m for _, m in trained if m is not None]
        label = row                                           # --reuse_only: name the seeds that exist
        if 0 < len(models) < len(args.seeds):
            label += f" (seeds {[s for s, m in trained if m is not None]})"
        cells = []
        for L in args.latencies:
            rs = [evaluate(args, m, latency=L, H_a=args.latency_H_a, seed_offset=first, **ev) for m in models]
            results[row, L] = sum(r["success_rate"] for r in rs) / len(rs) if rs else float("nan")
            mean = lambda k: np.nanmean([r[k] for r in rs]) if rs else float("nan")
            extra["continuity", label, L] = (f"{mean('boundary_change'):.4f} / {mean('inner_change'):.4f} "
                                             f"({mean('largest_boundary_change'):.4f})")
            total = lambda k: sum(r[k] for r in rs)
            extra["switches", label, L] = f"{total('side_switches')} / {total('obstacle')}"
            cells.append(pooled(rs) if rs else "not trained")
        print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
    titles = {"continuity": "Continuity at chunk boundaries: the mean |a_t - a_t-1| at the first step of a "
              "new chunk / between steps inside a chunk (each episode's largest first-step change, mean), "
              "in action units, averaged over the seeds",
              "switches": "Side switches between consecutive chunks / obstacle hits, over its episodes"}
    for table in ("continuity", "switches")[:1 + (args.world == "detour")]:
        print(f"\n{titles[table]}:\n\n{header}")
        for row in dict.fromkeys(r for k, r, _ in extra if k == table):
            print(f"| {row} | " + " | ".join(extra[table, row, L] for L in args.latencies) + " |")
    none, naive, rtc = (r[0] for r in LATENCY_ROWS[:3])
    for L in args.latencies:
        cost = results[none, 0] - results[none, L] if 0 in args.latencies else float("nan")
        if cost >= 0.2:
            share = lambda row: f"{(results[row, L] - results[none, L]) / cost:.0%}"
            rows = [k for k in {k for k, _ in results} - {none, naive} if not math.isnan(results[k, L])]
            best = max(rows, key=lambda k: results[k, L])
            print(f"\nlat={L}: stale chunks cost {cost:.1%}; RTC recovers {share(rtc)} of it, naive "
                  f"{share(naive)}; best in-painting row: {best} ({share(best)}).")
    if args.plot:                                       # python docs/figures.py --latency_table=... draws it
        os.makedirs(os.path.dirname(os.path.abspath(args.plot)), exist_ok=True)
        n = args.episodes * len(args.seeds)                 # episodes behind each point, pooled over seeds
        counts = {L: [round(results[k, L] * n) for k in (none, naive, rtc)] for L in args.latencies}
        with open(args.plot, "w") as f:
            json.dump({"world": args.world, "seeds": args.seeds, "episodes": n,
                       "rows": ["no RTC", "naive", "RTC"], "successes": counts}, f)
        print(f"\n(table written to {args.plot} for docs/figures.py)")


# ---- 5. training: the recipe over seeds ------------------------------------------------------------
def part_training(args):
    """The default recipe: success against training time for each seed, and the time to 90 / 95 / 98%."""
    runs = [train_run(args, {}, args.budget, seed, curve=True) for seed in args.seeds]
    print(f"\n### Training: success against steps (default config; seeds {args.seeds}; training time "
          "excludes the evaluations)\n")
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
        print(f"\n{target:.0%}: " + "; ".join(f"seed {s} {time_to(c, target)}" for s,
                                              (_, c) in zip(args.seeds, runs)))


# ---- 5d. the paper's recipe against this project's departures, one change at a time ------------------------
PAPER_ROWS = [  # (row, train.py overrides, seeds: 'all' or 'first')
    ("the paper's training: per-token t (mask_rule=token), one-hot targets",
     {"mask_rule": "token", "target_sigma": 0.0}, "all"),
    ("+ the block masking rule only", {"target_sigma": 0.0}, "all"),
    ("+ soft targets only", {"mask_rule": "token"}, "all"),
    ("both: this project's default", {}, "all"),
    ("the default without block 0's extra full masking (p_full_first=0)", {"p_full_first": 0.0}, "all"),
    ("the default without fully masked blocks but block 0's (p_full=0)", {"p_full": 0.0}, "all"),
    ("the paper's prompt (no grounding part), default training",
     {"colour_queries": False, "goal_query": False, "goal_offset": False, "agent_query": False,
      "obstacle_query": False}, "first"),
]


def train_seconds(args, overrides, seed):
    """The training time train.py logged for a run ('trained N steps in Xs'), or None."""
    path = os.path.join(args.runs, run_name({**world_of(args), **overrides}, seed), "train.log")
    lines = [l for l in open(path).read().splitlines()
             if l.startswith("trained ")] if os.path.exists(path) else []
    return int(lines[-1].split(" in ")[1].split("s")[0]) if lines else None


def part_paper_recipe(args):
    """From the paper's recipe to this project's, one change at a time: both held-out blocks, camera and
    background at level 3 (the detour world: obstacle hits), and the training time. Runs train seed by seed
    (every row's first seed, then the next), each printed as it ends, so a partial run is a screen; the table
    comes last."""
    from data.perturb import Perturbation
    rows = [(n, o, args.seeds if w == "all" else args.seeds[:1]) for n, o, w in PAPER_ROWS if wanted(args, n)]
    cols = [("seeds 0-199", {}), ("seeds 10000-10199", {"seed_offset": 10000})]
    if args.world == "reach2d":                            # the detour world reports obstacle hits instead
        cols += [("camera level 3", {"perturb": Perturbation("camera", 3)}),
                 ("background level 3", {"perturb": Perturbation("background", 3)})]
    hits = args.world == "detour"
    results = {}
    for seed in args.seeds:
        for name, over, seeds in rows:
            if seed not in seeds:
                continue
            model, _ = train_run(args, over, args.budget, seed)
            if model is None:
                continue
            results[name, seed] = [evaluate(args, model, **kw) for _, kw in cols]
            print(f"  {name}, seed {seed}: " + ", ".join(f"{c} {cell(r)}" for (c, _),
                                                         r in zip(cols, results[name, seed]))
                  + f"; trained in {train_seconds(args, over, seed)} s", file=sys.stderr, flush=True)
    print(f"\n### The paper's recipe against this project's ({args.world}, {args.episodes} episodes per "
          f"cell, pooled success [95% CI] (each seed); training seeds {args.seeds})\n")
    print("| recipe | seeds | " + " | ".join(c for c, _ in cols) + " | obstacle hits (each block)" * hits
          + " | training s (each seed) |")
    print("|---|---|" + "---|" * (len(cols) + 1 + hits))
    for name, over, seeds in rows:
        have = [s for s in seeds if (name, s) in results]
        if not have:
            print(f"| {name} | {seeds} | not trained |" + " |" * (len(cols) + hits))
            continue
        cells = [pooled([results[name, s][i] for s in have]) for i in range(len(cols))]
        if hits:                                           # summed over the seeds, per held-out block
            cells.append(" / ".join(str(sum(results[name, s][i]["obstacle"] for s in have)) for i in (0, 1)))
        times = " / ".join(str(train_seconds(args, over, s)) for s in have)
        print(f"| {name} | {', '.join(map(str, have))} | " + " | ".join(cells) + f" | {times} |", flush=True)


# ---- 6. robustness (LIBERO-Plus style) -------------------------------------------------------------
def part_robustness(args):
    from data.perturb import TYPES, Perturbation
    models = [train_run(args, {}, args.budget, s)[0] for s in args.seeds]
    print(f"\n### Robustness: success under evaluation-time perturbations, seeds {args.seeds} pooled "
          "(trained on the clean world, with training-time augmentation)\n")
    print("| perturbation | " + " | ".join(f"level {lv}" for lv in args.levels) + " |")
    print("|---|" + "---|" * len(args.levels))
    clean = pooled([evaluate(args, m) for m in models])
    for kind in TYPES:
        cells = [clean if lv == 0 else pooled([evaluate(args, m, perturb=Perturbation(kind, lv))
                                                for m in models]) for lv in args.levels]
        print(f"| {kind} | " + " | ".join(cells) + " |", flush=True)


def part_demos(args):
    """Training on recorded demonstrations (train.py --dataset): success against the number of episodes,
    and the step at which the goal answer forms (the log's 'goal miss' first at or below 5%)."""
    from data.episodes import build_reach2d
    print("\n### Recorded demonstrations: success against the number of episodes (`--dataset`)\n")
    print(f"| episodes | frames | repoint_frac | {block_headers(args)} | goal answer formed at step (each "
          "seed) |\n|---|---|---|---|---|---|")
    fracs = [None] + [0.0] * ("no_repoint" in args.rows)          # None: train.py's default
    for count in args.demo_counts:
        path = os.path.join(args.runs, f"demos{count}.npz")
        if not os.path.exists(path):
            build_reach2d(path, episodes=count)
        with np.load(path) as z:                               # reads one key, not the whole file
            frames = len(z["episode_index"])
        for frac in fracs:
            over = {"dataset": path, **({} if frac is None else {"repoint_frac": frac})}
            models = [train_run(args, over, args.budget, s)[0] for s in args.seeds]
            r = [pooled([evaluate(args, m, seed_offset=o) for m in models]) for o in (0, 10000)]
            formed = " / ".join(formed_at(os.path.join(args.runs, run_name(over, s), "train.log"))
                                for s in args.seeds)
            print(f"| {count} | {frames} | {'default' if frac is None else frac} | {r[0]} | {r[1]} | "
                  f"{formed} |", flush=True)


def formed_at(log_path, miss=5):
    """The first logged step whose goal miss (train.py's grounding probe) is at or below `miss` percent."""
    lines = [line for line in open(log_path) if "goal miss" in line]
    steps = [line.split()[1].split("/")[0] for line in lines
             if float(line.split("goal miss ")[1].split("%")[0]) <= miss]
    return steps[0] if steps else "never"


DETOUR_ONLY = ("detour",)              # parts that need the obstacle
PARTS = {"design": part_design, "decoders": part_decoders, "modes": part_modes, "detour": part_detour,
         "latency": part_latency, "training": part_training, "paper_recipe": part_paper_recipe,
         "robustness": part_robustness, "demos": part_demos, **bench_rtc.PARTS, **bench_speed.PARTS}


def parse_decode(text):
    """'key=value,...' -> {key: value} over policy.DECODE_OPTIONS (values: Python literals or bare words)."""
    out = {}
    for item in filter(None, text.split(",")):
        key, _, val = item.partition("=")
        if key not in DECODE_OPTIONS or not val:
            keys = ", ".join(DECODE_OPTIONS)
            raise SystemExit(f"--decode: {item!r} is not key=value with a key from {keys}")
        try:
            out[key] = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            out[key] = val
    return out


# --quick: a smoke run of every part (tiny models, a few steps, a few episodes); else the full tables
QUICK = dict(episodes=3, latencies="0,4", seeds="0", demo_counts="4", repeats=3, image_sizes=[32],
             eval_interval=1, levels=[0, 5],
             budget=["--max_iters=2", "--batch_size=4", "--stats_samples=32", "--d_model=32", "--n_layer=2"])
FULL = dict(episodes=200, latencies="0,1,2,4,6,8", seeds="0,1,2", demo_counts="500,1000,2000,4000",
            repeats=100, image_sizes=[32, 64, 96, 128], eval_interval=500, levels=[0, 1, 2, 3, 4, 5],
            budget=[])
# ---- config (python experiments/bench.py --key=value; --quick alone is --quick=True) --------------------
CONFIG = dict(
    part="",                 # comma-separated parts ('': all of them, bench.PARTS)
    quick=False,             # a smoke run of every part: tiny models, 2 training steps, 3 episodes
    runs="runs",             # folder of the checkpoints bench trains and reuses
    retrain=False,           # train again even when a checkpoint exists
    reuse_only=False,        # train nothing: rows without checkpoints say so
    rows="",                 # design, decoders, latency: only rows whose name contains one of these
                             # (latency: and the baselines); demos: 'no_repoint' adds repoint_frac=0 rows
    episodes=None,           # per cell (default 200; --quick: 3)
    latency_H_a=8,           # latency: steps executed per chunk, whatever the checkpoint's (L <= H_a)
    latencies="",            # latency: the delays L (default 0,1,2,4,6,8; --quick: 0,4)
    seed_offset=0,           # latency: its first held-out episode seed (10000: the second block)
    plot="runs/latency.json",  # latency: where to write success against latency, for docs/figures.py
    before="",               # step_speed: an older checkout (or its tbd_vla.py) to time side by side
    torch_compile=False,     # speed: add a torch.compile row to the breakdown
    device="cpu",
    train_args="",           # extra train.py flags for every run, e.g. '--max_iters=500'
    seeds="",                # training seeds for every part that trains (default 0,1,2; --quick: 0)
    demo_counts="",          # demos: episode counts, each trained on every seed (default 500,1000,2000,4000)
    world="reach2d",         # the world every part trains and runs on: 'reach2d' or 'detour'
    decode="",               # decoding options for every evaluation, e.g. 'temperature=1.0,decoding=mode'
)
# ------------------------------------------------------------------------------------------------------------


def main(argv=None):
    config = dict(CONFIG)
    sample.parse_config(config, sys.argv[1:] if argv is None else argv, script=(__doc__, __file__))
    args = types.SimpleNamespace(**config)
    args.part = args.part or ",".join(PARTS)
    if args.world not in reach2d.WORLDS:
        raise SystemExit(f"--world={args.world!r} is not one of {reach2d.WORLDS}")
    args.decode = parse_decode(args.decode)
    args.device = pick_device(args.device)
    # the default checkpoint of a training seed: what the timing parts and the RTC diagnosis run
    args.default_model = lambda seed=0: train_run(args, {}, args.budget, seed)[0]
    unknown = set(args.part.split(",")) - set(PARTS)
    if unknown:
        raise SystemExit(f"unknown part(s) {sorted(unknown)}; choose from {', '.join(PARTS)}")
    for key, value in (QUICK if args.quick else FULL).items():       # what the command line left unset
        if not getattr(args, key, None):
            setattr(args, key, value)
    args.budget = args.budget + args.train_args.split()
    args.latencies = [int(x) for x in args.latencies.split(",")]
    args.seeds = [int(x) for x in args.seeds.split(",")]
    args.demo_counts = [int(x) for x in args.demo_counts.split(",")]
    print(f"bench: {torch.get_num_threads()} threads, device {args.device}, {args.episodes} episodes "
          "per cell")
    for p in args.part.split(","):
        if p in DETOUR_ONLY and args.world != "detour":
            print(f"\n(part {p}: detour world only; run it with --world=detour)")
            continue
        t0 = time.time()
        PARTS[p](args)
        print(f"  part {p}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
