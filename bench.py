"""Reproduce the paper's analyses on the toy world; prints markdown tables.

    python bench.py                         # every part (tens of minutes on 2 cores)
    python bench.py --part=speed,growth     # only some parts: design, latency, speed, growth, training, robustness
    python bench.py --quick                 # tiny budgets, a few minutes; the test suite runs it smaller still

Every success rate is over the same held-out episode seeds (0..episodes-1), with its 95% Wilson interval.
Checkpoints are trained with train.py into --runs (reused when they exist) with the same budget each.
"""
import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

import torch

from data import reach2d
from sample import pick_device, run_eval, to_batch, wilson_interval
from tbd_vla import TBDConfig, TBDVLA, load_checkpoint

ROOT = os.path.dirname(os.path.abspath(__file__))


def train_run(name, args, overrides, budget):
    """Train (or reuse) runs/<name>/ckpt.pt with train.py; returns (model, wall seconds or None if reused)."""
    out = os.path.join(args.runs, name)
    ckpt = os.path.join(out, "ckpt.pt")
    wall = None
    if not os.path.exists(ckpt) or args.retrain:
        cmd = [sys.executable, "train.py", f"--out_dir={out}", "--eval_episodes=0", *budget,
               *(f"--{k}={v}" for k, v in overrides.items())]
        print(f"  training {name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        t0 = time.time()
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        wall = time.time() - t0
    model, _ = load_checkpoint(ckpt, args.device)
    return model.eval(), wall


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
def part_design(args):
    rows = [  # (row name, the decoder it stands for, train overrides, eval settings)
        ("m=4, n_d=2, expectation (TBD-VLA default)", "", {}, {}),
        ("m=4, n_d=2, argmax", "", {}, dict(decoding="argmax")),
        ("m=4, n_d=1", "", {}, dict(n_d=1)),
        ("m=4, n_d=B=8", "token by token in a block (autoregressive token VLAs)", {}, dict(n_d=8)),
        ("m=1, n_d=2", "temporally autoregressive, one timestep per block", {"m": 1}, {}),
        ("m=16, n_d=2", "discrete diffusion over the whole chunk (Discrete Diffusion VLA)", {"m": 16}, {}),
        ("m=16, n_d=1", "one-shot parallel decoding (OpenVLA-OFT)", {"m": 16}, dict(n_d=1)),
        ("m=4, per-token t (paper's literal rule)", "", {"mask_rule": "token"}, {}),
    ]
    print("\n### Design choices\n")
    print("| configuration | stands for | success [95% CI] | latency/chunk (ms) | passes/chunk (counted) | ceil(H_a/m)*n_d |")
    print("|---|---|---|---|---|---|")
    for name, peer, over, ev in rows:
        tag = "default" if not over else "_".join(f"{k}{v}" for k, v in over.items())
        model, _ = train_run(tag, args, over, args.budget)
        r = run_eval(model, args.episodes, device=args.device, **ev)
        n_d = ev.get("n_d", model.cfg.n_d)
        print(f"| {name} | {peer} | {cell(r)} | {r['latency_ms_median']:.1f} | {r['forward_passes_per_chunk']:.2f} | "
              f"{math.ceil(model.cfg.H_a / model.cfg.m) * n_d} |", flush=True)


# ---- 2. latency and real-time chunking --------------------------------------------------------------
def part_latency(args):
    model, _ = train_run("default", args, {}, args.budget)
    print("\n### Latency and real-time chunking (delay L in environment steps)\n")
    print("| L | no RTC (stale obs, from index 0) | naive async (from index L) | RTC (in-paint L, from index L) |")
    print("|---|---|---|---|")
    results = {}
    for L in args.latencies:
        row = [run_eval(model, args.episodes, latency=L, rtc=mode, device=args.device) for mode in ("none", "naive", "rtc")]
        results[L] = [r["success_rate"] for r in row]
        print(f"| {L} | " + " | ".join(cell(r) for r in row) + " |", flush=True)
    L = max(args.latencies)
    base, none, rtc = results[0][0] if 0 in results else float("nan"), results[L][0], results[L][2]
    cost = base - none
    print(f"\nAt L={L}: latency costs {cost:.1%} without RTC; RTC recovers "
          + (f"{(rtc - none) / cost:.0%} of it." if cost > 0 else "nothing measurable (latency cost nothing)."))
    if args.plot and len(results) > 1:
        plot_latency(results, args.plot)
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
    d.text(((x0 + x1) // 2 - 40, size[1] - 18), "latency L (steps)", fill="black")
    for i, (name, rgb) in enumerate((("no RTC", (200, 40, 40)), ("naive", (230, 150, 0)), ("RTC", (30, 120, 220)))):
        pts = [(px(L), py(results[L][i])) for L in Ls]
        d.line(pts, fill=rgb, width=2)
        d.text((x0 + 8, y1 - 48 + 14 * i), name, fill=rgb)               # legend, bottom left
    img.save(path)


# ---- 3. speed breakdown -----------------------------------------------------------------------------
def part_speed(args):
    model, _ = train_run("default", args, {}, args.budget)
    env = reach2d.Reach2D()
    obs = to_batch([env.reset(0)], args.device)
    c = model.cfg
    steps = [("baseline: all K blocks, no cache", dict(horizon=c.H_p, use_cache=False)),
             ("+ decode as needed (ceil(H_a/m) blocks)", dict(horizon=c.H_a, use_cache=False)),
             ("+ prefix KV cache", dict(horizon=c.H_a, use_cache=True))]
    print(f"\n### Inference speed breakdown (batch 1, median of {args.repeats} chunks after warm-up, "
          f"{torch.get_num_threads()} threads, {args.device})\n")
    print("| step | ms/chunk | speed-up vs previous | vs baseline |")
    print("|---|---|---|---|")
    times = []
    with torch.no_grad():
        for name, kw in steps:
            times.append(median_ms(lambda: model.predict_action_chunk(obs, **kw), args.repeats))
        if args.compile:
            model.forward = torch.compile(model.forward, dynamic=True)
            steps.append(("+ torch.compile", steps[-1][1]))
            times.append(median_ms(lambda: model.predict_action_chunk(obs, **steps[-1][1]), args.repeats, warmup=20))
    for i, ((name, _), t) in enumerate(zip(steps, times)):
        prev = f"{times[i - 1] / t:.2f}x" if i else ""
        print(f"| {name} | {t:.2f} | {prev} | {times[0] / t:.2f}x |")
    K, K_exec = c.H_p // c.m, math.ceil(c.H_a / c.m)
    print(f"\nDecode-as-needed: {times[0] / times[1]:.2f}x measured; the pass count alone predicts K/ceil(H_a/m) = "
          f"{K / K_exec:.2f}x.")


# ---- 4. cost growth ---------------------------------------------------------------------------------
def part_growth(args):
    print(f"\n### Cost growth: latency per chunk against prefix length (untrained weights, batch 1, median of "
          f"{args.repeats})\n")
    print("| visual tokens V | prefix P | no cache (ms) | KV cache (ms) | cache speed-up |")
    print("|---|---|---|---|---|")
    for size in args.image_sizes:
        torch.manual_seed(0)
        cfg = TBDConfig(image_size=size, words=reach2d.VOCAB, ground_colours=reach2d.COLOUR_NAMES)
        model = TBDVLA(cfg).eval()
        obs = {"observation.image": torch.randint(0, 256, (1, size, size, 3), dtype=torch.uint8),
               "observation.state": torch.zeros(1, 4), "task": ["reach the red target"]}
        with torch.no_grad():
            t_nc = median_ms(lambda: model.predict_action_chunk(obs, use_cache=False), args.repeats)
            t_c = median_ms(lambda: model.predict_action_chunk(obs, use_cache=True), args.repeats)
        print(f"| {model.V} | {model.P} | {t_nc:.2f} | {t_c:.2f} | {t_nc / t_c:.2f}x |", flush=True)
    # training: one doubled-layout pass against K separate passes of the inference path, same batch
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from test_train_equals_inference import cached_block_losses
    from tbd_vla import mask_tokens, normalize, to_bins
    import numpy as np
    from train import to_torch
    torch.manual_seed(0)
    model = TBDVLA(TBDConfig(words=reach2d.VOCAB, ground_colours=reach2d.COLOUR_NAMES))
    batch = to_torch(reach2d.training_batch(np.random.default_rng(0), 32, model.cfg.H_p), "cpu")
    N = batch["action"].shape[0]
    x0 = to_bins(normalize(batch["action"], model.action_lo, model.action_hi), model.cfg.N_b).view(N, -1)
    g = lambda: torch.Generator().manual_seed(3)
    xt, masked = mask_tokens(x0 + model.tok.bin0, model.B, model.tok.MASK, model.cfg.mask_rule, model.cfg.p_full,
                             model.cfg.p_full_first, g())

    def one_pass():
        model.zero_grad()
        loss = model.loss(batch, generator=g())["action_loss"]
        loss.backward()
        return loss

    def k_passes():
        model.zero_grad()
        loss = cached_block_losses(model, batch, x0, xt, masked)
        loss.backward()
        return loss

    a, b = one_pass().item(), k_passes().item()
    t1, tk = median_ms(one_pass, max(5, args.repeats // 10), 2), median_ms(k_passes, max(5, args.repeats // 10), 2)
    print(f"\nTraining step (forward + backward, batch {N}): doubled layout {t1:.1f} ms (action loss {a:.5f}) against "
          f"{model.K} separate passes {tk:.1f} ms (loss {b:.5f}): {tk / t1:.2f}x.")


# ---- 5. training ------------------------------------------------------------------------------------
def part_training(args):
    out = os.path.join(args.runs, "training_curve")
    cmd = [sys.executable, "train.py", f"--out_dir={out}", *args.budget, f"--eval_interval={args.eval_interval}",
           f"--eval_episodes={args.episodes}"]
    print(f"  training with evaluations: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    log = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    curve = [json.loads(line.split("EVAL ", 1)[1]) for line in log.splitlines() if line.startswith("EVAL ")]
    print("\n### Training: success against steps (default config)\n")
    print("| step | training wall time (s) | success [95% CI] |")
    print("|---|---|---|")
    for e in curve:
        lo, hi = wilson_interval(round(e["success_rate"] * e["episodes"]), e["episodes"])
        print(f"| {e['iter']} | {e['train_seconds']:.0f} | {e['success_rate']:.1%} [{lo:.0%}, {hi:.0%}] |")
    for target in (0.9, 0.95):
        hit = next((e for e in curve if e["success_rate"] >= target), None)
        print(f"\n{target:.0%} success: " + (f"step {hit['iter']}, {hit['train_seconds']:.0f} s of training"
                                               if hit else "not reached within the budget"))


# ---- 6. robustness (LIBERO-Plus style) -------------------------------------------------------------
def part_robustness(args):
    from data.perturb import TYPES, Perturbation
    model, _ = train_run("default", args, {}, args.budget)
    print("\n### Robustness: success under evaluation-time perturbations (trained on the clean world)\n")
    print("| perturbation | " + " | ".join(f"level {lv}" for lv in args.levels) + " |")
    print("|---|" + "---|" * len(args.levels))
    clean = run_eval(model, args.episodes, device=args.device)
    for kind in TYPES:
        cells = [cell(clean) if lv == 0 else cell(run_eval(model, args.episodes, device=args.device,
                                                               perturb=Perturbation(kind, lv))) for lv in args.levels]
        print(f"| {kind} | " + " | ".join(cells) + " |", flush=True)


PARTS = {"design": part_design, "latency": part_latency, "speed": part_speed, "growth": part_growth,
         "training": part_training, "robustness": part_robustness}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default=",".join(PARTS), help=f"comma-separated, from {', '.join(PARTS)}")
    ap.add_argument("--quick", action="store_true", help="tiny budgets (minutes, not tens of minutes)")
    ap.add_argument("--runs", default="runs", help="folder of the checkpoints bench trains and reuses")
    ap.add_argument("--retrain", action="store_true", help="train again even when a checkpoint exists")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--plot", default="docs/latency.png", help="where to draw success against latency ('' = no plot)")
    ap.add_argument("--compile", action="store_true", help="add a torch.compile row to the speed breakdown")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--train_args", default="", help="extra train.py flags for every run, e.g. '--max_iters=500'")
    args = ap.parse_args(argv)
    args.device = pick_device(args.device)
    unknown = set(args.part.split(",")) - set(PARTS)
    if unknown:
        ap.error(f"unknown part(s) {sorted(unknown)}; choose from {', '.join(PARTS)}")
    if args.quick:
        args.episodes = args.episodes or 50
        args.budget = ["--max_iters=300", "--batch_size=16", "--d_model=32", "--n_layer=2"]
        args.repeats, args.image_sizes, args.latencies, args.eval_interval = 20, [32, 64], [0, 4], 150
        args.levels = [0, 1, 5]
    else:
        args.episodes = args.episodes or 200
        args.budget = []
        args.repeats, args.image_sizes, args.latencies, args.eval_interval = 100, [32, 64, 96, 128], [0, 1, 2, 4], 600
        args.levels = [0, 1, 2, 3, 4, 5]
    args.budget = args.budget + args.train_args.split()
    print(f"bench: {torch.get_num_threads()} threads, device {args.device}, {args.episodes} episodes per cell")
    for p in args.part.split(","):
        PARTS[p](args)


if __name__ == "__main__":
    main()
