"""The timing parts of bench.py (`python experiments/bench.py --part=speed,growth,step_speed`): inference
speed, its growth with the prefix, and one training step side by side. Medians of many calls after a warm-up;
run one job at a time, as two on the same cores spoil both.
"""
import contextlib
import inspect
import math
import os
import statistics
import sys
import time
import weakref

import numpy as np
import torch

from data import reach2d
from policy import TBDPolicy, model_inputs, model_loss
from sample import to_batch, to_torch
from tbd_grounding import build_model

GROUNDING = weakref.WeakKeyDictionary()    # a bench model's grounding part (bench.train_run records it)


def grounding_of(model):
    return GROUNDING.get(model)


def decode(model, obs, horizon=None, frozen=None, **options):
    """A chunk of a batched observation dict, decoded by a TBDPolicy of the model (and its grounding part)
    with the decoding options: the policy's one decode path."""
    policy = TBDPolicy(model, grounding_of(model), **options)
    return policy.decode(obs, horizon or model.cfg.H_a, frozen)


def median_ms(fn, repeats, warmup=5):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)



def part_speed(args):
    """The decoder's speed-ups one at a time on the default checkpoint: decode only the blocks needed,
    then the prefix KV cache (and torch.compile with --compile)."""
    model = args.default_model()
    env = reach2d.Reach2D(world=args.world)
    obs = to_batch([env.reset(0)], args.device)
    c = model.cfg
    cached = TBDPolicy(model, grounding_of(model))                # made once: the loop times decoding
    uncached = TBDPolicy(model, grounding_of(model), use_cache=False)
    steps = [("baseline: all K blocks, no cache", lambda: uncached.decode(obs, c.H_p)),
             ("+ decode as needed (ceil(H_a/m) blocks)", lambda: uncached.decode(obs, c.H_a)),
             ("+ prefix KV cache", lambda: cached.decode(obs, c.H_a))]
    print(f"\n### Inference speed breakdown (batch 1, median of {args.repeats} chunks after warm-up, "
          f"{torch.get_num_threads()} threads, {args.device})\n")
    print("| step | ms/chunk | speed-up vs previous | vs baseline |")
    print("|---|---|---|---|")
    times = []
    with torch.no_grad():
        for name, fn in steps:
            times.append(median_ms(fn, args.repeats))
        if args.torch_compile:
            model.forward = torch.compile(model.forward, dynamic=True)
            steps.append(("+ torch.compile", steps[-1][1]))
            times.append(median_ms(steps[-1][1], args.repeats, warmup=20))
    for i, ((name, _), t) in enumerate(zip(steps, times)):
        prev = f"{times[i - 1] / t:.2f}x" if i else ""
        print(f"| {name} | {t:.2f} | {prev} | {times[0] / t:.2f}x |")
    K, K_exec = c.H_p // c.m, math.ceil(c.H_a / c.m)
    print(f"\nDecode-as-needed: {times[0] / times[1]:.2f}x measured; the pass count alone predicts "
          "K/ceil(H_a/m) = "
          f"{K / K_exec:.2f}x.")
    # exactness of the cache on the held-out first observations, one batch: the same tokens, the same probs
    held_out = to_batch([env.reset(s) for s in range(args.episodes)], args.device)
    with torch.no_grad():
        fast = cached.decode(held_out, c.H_a)
        slow = uncached.decode(held_out, c.H_a)
    same = (fast["tokens"] == slow["tokens"]).all(dim=1).sum().item()
    gap = (fast["probs"] - slow["probs"]).abs().max().item()
    print(f"KV cache against recomputing, the first chunk of held-out seeds 0-{args.episodes - 1}: "
          f"{same} of {args.episodes} chunks the same tokens; largest |probability difference| {gap:.1e}.")



def default_training_setup(device, seed=0):
    """train.py's default model, optimizer and batch source (fresh Reach2D scenes with its data settings)."""
    import train
    torch.manual_seed(seed)
    model, grounding = build_model(reach2d.WORLD_OPTIONS["reach2d"])
    model = model.to(device).train()
    GROUNDING[model] = grounding
    opt = train.make_optimizer(TBDPolicy(model, grounding), None)
    rng = np.random.default_rng(seed)
    kw = dict(noise_frac=train.noise_frac, noise_std=train.noise_std, random_vel_frac=train.random_vel_frac,
              augment_frac=train.augment_frac, rephrase_frac=train.rephrase_frac,
              filler_frac=train.filler_frac)
    return model, opt, lambda: to_torch(reach2d.training_batch(rng, train.batch_size, model.cfg.H_p,
                                                               **kw), device)


def timed_step(model, opt, next_batch, loss_fn=None, autocast=None):
    """One training step as train.py runs it, by phase: data, forward (the loss), backward, clip + AdamW
    (ms)."""
    t = [time.perf_counter()]
    batch = next_batch()
    t.append(time.perf_counter())
    with autocast or torch.autocast("cpu", enabled=False):
        out = (loss_fn or (lambda b: model_loss(model, b, grounding=grounding_of(model))))(batch)
    t.append(time.perf_counter())
    opt.zero_grad(set_to_none=True)
    out["loss"].backward()
    t.append(time.perf_counter())
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    t.append(time.perf_counter())
    return 1000 * np.diff(t)



def load_model_module(path):
    """The model module of an older checkout, to time beside this one: path is its directory or its
    tbd_vla.py; the module is its tbd_grounding.py where that builds the model (build_model), else its
    tbd_variants.py (the model with the grounding part, before one class per name), else tbd_vla.py (before
    the split into three files). This checkout's modules are left as they were."""
    import importlib
    directory = os.path.abspath(path if os.path.isdir(path) else os.path.dirname(path))
    names = ("tbd_vla", "tbd_grounding", "tbd_variants", "tbd_checkpoint")
    saved = {n: sys.modules.pop(n) for n in names if n in sys.modules}
    sys.path.insert(0, directory)
    try:
        has = lambda name: os.path.exists(os.path.join(directory, f"{name}.py"))
        grounding_py = os.path.join(directory, "tbd_grounding.py")
        grounding = has("tbd_grounding") and "def build_model" in open(grounding_py).read()
        top = "tbd_grounding" if grounding else "tbd_variants" if has("tbd_variants") else "tbd_vla"
        return importlib.import_module(top)
    finally:
        sys.path.remove(directory)
        for n in names:
            sys.modules.pop(n, None)
        sys.modules.update(saved)


def older_model(module, options):
    """(model, its loss of a batch) of an older checkout's module (load_model_module)."""
    if hasattr(module, "build_model"):                      # one class per name: this layout
        model, grounding = module.build_model(options)
        return model, lambda b: model_loss(model, b, grounding=grounding)
    model = module.TBDVLA(module.TBDConfig.from_dict(options))
    if "batch" in inspect.signature(model.loss).parameters:   # before the split: loss(batch)
        return model, model.loss
    labels = lambda b: {k: v for k, v in b.items() if k.startswith(("ground.", "action.prefix_steps"))}
    return model, lambda b: model.loss(*model_inputs(model, b), b["action"], b.get("action_is_pad"),
                                       labels(b))


def part_step_speed(args):
    """One default training step in several ways, side by side in one process, in turn step by step (so the
    machine's drift hits them alike), on the same prepared batches (data excluded, timed apart):
    --before=<an older checkout or its tbd_vla.py> (today's step), this model eagerly, with 1 thread, with
    bf16 autocast, and compiled as train.py --torch_compile=True compiles it (its compile time apart)."""
    model, opt, next_batch = default_training_setup(args.device)
    n = 4 if args.quick else args.repeats
    data_ms = median_ms(next_batch, n, warmup=2)
    batches = [next_batch() for _ in range(4)]
    threads = torch.get_num_threads()
    # (name, model, optimizer, step kwargs, context)
    rows = []
    if args.before:
        old = load_model_module(args.before)
        torch.manual_seed(0)
        m0, loss_fn = older_model(old, reach2d.WORLD_OPTIONS["reach2d"])
        m0.to(args.device).train()
        m0.load_state_dict(model.state_dict(), strict=False)              # an older file may lack stats_set
        rows.append((f"before ({os.path.relpath(args.before)}), eager", m0,
                     torch.optim.AdamW(m0.parameters()),
                     {"loss_fn": loss_fn}, contextlib.nullcontext))
    rows.append(("this tbd_vla.py, eager", model, opt, {}, contextlib.nullcontext))

    @contextlib.contextmanager
    def one_thread():
        torch.set_num_threads(1)
        yield
        torch.set_num_threads(threads)
    if threads > 1:
        rows.append(("this tbd_vla.py, eager, 1 thread", model, opt, {}, one_thread))
    rows.append(("this tbd_vla.py, bf16 autocast", model, opt,
                 {"autocast": torch.autocast("cpu", dtype=torch.bfloat16)}, contextlib.nullcontext))
    if not args.quick:                      # train.py --torch_compile=True: the policy's forward, compiled
        compiled = torch.compile(TBDPolicy(model, grounding_of(model)))
        loss_fn = lambda b: {"loss": compiled(b)[0]}
        t0 = time.perf_counter()
        for i in range(3):
            timed_step(model, opt, lambda: batches[i % 4], loss_fn=loss_fn)
        compile_s = time.perf_counter() - t0
        rows.append((f"this tbd_vla.py, compiled as train.py --torch_compile=True does ({compile_s:.0f} s to "
                     "compile)",
                     model, opt, {"loss_fn": loss_fn}, contextlib.nullcontext))
    times = [[] for _ in rows]
    for i in range(n + 3):
        for (name, m, o, kw, ctx), t in zip(rows, times):
            with ctx():
                t.append(timed_step(m, o, lambda: batches[i % 4], **kw)[1:].sum())
    print(f"\n### One default training step, side by side (batch 32, median of {n} steps after 3 warm-up, "
          "run in turn; "
          f"{threads} threads unless said, {args.device}; data apart: {data_ms:.1f} ms per batch)\n")
    print("| step (model only: forward, backward, clip + AdamW) | ms | speed-up over the first row "
          "|\n|---|---|---|")
    first = statistics.median(times[0][3:])
    for (name, *_), t in zip(rows, times):
        print(f"| {name} | {statistics.median(t[3:]):.1f} | {first / statistics.median(t[3:]):.2f}x |")



def part_growth(args):
    print("\n### Cost growth: latency per chunk against prefix length (untrained weights, batch 1, median "
          "of "
          f"{args.repeats})\n")
    print("| visual tokens V | prefix P | no cache (ms) | KV cache (ms) | cache speed-up |")
    print("|---|---|---|---|---|")
    for size in args.image_sizes:
        torch.manual_seed(0)
        model, grounding = build_model({**reach2d.MODEL_OPTIONS, "image_size": size})
        model.eval()
        obs = {"observation.image": torch.randint(0, 256, (1, size, size, 3), dtype=torch.uint8),
               "observation.state": torch.zeros(1, 4), "task": ["reach the red target"]}
        with torch.no_grad():
            uncached = TBDPolicy(model, grounding, use_cache=False)    # made once: the loop times decoding
            cached = TBDPolicy(model, grounding)
            t_nc = median_ms(lambda: uncached.decode(obs, model.cfg.H_a), args.repeats)
            t_c = median_ms(lambda: cached.decode(obs, model.cfg.H_a), args.repeats)
        print(f"| {model.spans['visual'].stop} | {model.P} | {t_nc:.2f} | {t_c:.2f} | {t_nc / t_c:.2f}x |",
              flush=True)


PARTS = {"speed": part_speed, "growth": part_growth, "step_speed": part_step_speed}
