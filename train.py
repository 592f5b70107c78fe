"""Train a TBD-VLA policy on the Reach2D toy world, then evaluate it in closed loop.

    python train.py                          # the default config, on the CPU in a few minutes
    python train.py --max_iters=200 --eval_episodes=20
    python train.py --init_from=resume       # continue from out_dir/ckpt.pt
    torchrun --standalone --nproc_per_node=2 train.py   # data-parallel (DDP): gloo on CPU, nccl on CUDA

Config: the plain globals below; override any of them with --key=value (values are Python literals).
Each batch is fresh scenes drawn from the training seeds (>= reach2d.TRAIN_SEED_MIN), rendered on the fly,
so the training set never repeats and never meets the evaluation seeds (0..episodes-1).

Under torchrun, `batch_size` is the global batch: each of the W processes draws batch_size / W scenes
from its own seed stream, and DDP averages the gradients, so one optimizer step sees the same number of
samples as in one process and learning_rate needs no change. Only rank 0 logs, saves and evaluates.
"""
import json
import os
import sys
import time
from contextlib import nullcontext

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

from data import episodes, reach2d
from policy import TBDPolicy, lerobot_ranges, task_words, warmup_stable_decay
from sample import (format_result, grounding_misses, metaworld_evaluate, parse_config, pick_device, run_eval,
                    to_torch)
from tbd_checkpoint import load_checkpoint, save_checkpoint
from tbd_grounding import GroundingConfig, build_model as build_toy_model, grounding_options
from tbd_vla import TBDConfig

_names_before_config = set(globals())
# ---- config ------------------------------------------------------------------------------------------
out_dir = "out"
init_from = "scratch"        # 'scratch' or 'resume' (from out_dir/ckpt.pt)
seed = 0
device = "auto"              # 'auto' picks cuda, then mps, then cpu
torch_compile = False        # torch.compile the loss for training (the uncompiled model is saved)
cpu_bf16 = False             # bf16 autocast on a CPU too (CUDA always uses it); pays only with AMX
# optimisation (paper: AdamW, weight decay 0.01, warmup, cosine decay; lr sized for training from scratch)
batch_size = 32
max_iters = 3600             # 2000 reach 100% too, but not the camera robustness (docs/results.md)
learning_rate = 2e-3
min_lr = 1e-4
warmup_iters = 200
decay_iters = 1000           # lr holds, then decays (cosine) over the last decay_iters steps; 0 = all
weight_decay = 0.01
grad_clip = 1.0
# data
noise_frac = 0.6             # share of rollouts driven by a noisy expert (labels stay clean)
noise_std = 0.02             # action noise, arena units per step
random_vel_frac = 0.3        # share of frames whose velocity is replaced by a random one (labels follow it)
labels = "clean"             # 'clean': the expert's actions from the frame; 'recorded': the noisy rollout's
colour_queries = True        # the toy's "where is the <colour> target?" queries in the prompt
augment_frac = 0.5           # share of samples seen through a random camera, background, sensor (augment.py)
repoint_frac = 0.3           # a file: share of tasks re-pointed at another target (grounding loss only)
rephrase_frac = 0.5          # share of instructions re-drawn from the larger set of training phrasings
filler_frac = 0.2            # share of instructions given one made-up word (so unseen words are skipped)
stats_samples = 2048         # samples used for the MinMax normalization statistics
prefix_frac = 0.0            # training-time RTC: share of samples whose first d ~ U{1..prefix_max} are given
prefix_max = 8               # the largest latency trained for (L <= H_p - H_a)
prefix_noise = 0.0           # 0: the expert's prefix; > 0: a perturbed expert's, which the labels correct
state_noise = 0.0            # a file: Gaussian noise on the state, as a share of each dimension's range
# logging, checkpoints, evaluation
log_interval = 100
ckpt_interval = 1000
eval_episodes = 200          # held-out toy episodes (a Meta-World file: 50 a task; 0: none)
eval_block2 = 10000          # the final evaluation also runs seeds eval_block2.. (held-out block 2; -1: skip)
dataset = ""                 # a .npz episode file (data/episodes.py); "" = fresh Reach2D scenes every batch
world = "reach2d"            # 'reach2d', or 'detour': an obstacle with two ways round it (data/detour.py)
probe_scenes = 64            # log how often the goal answer misses on this many held-out scenes (0: never)
eval_interval = 0            # also evaluate every this many steps (0: only at the end)
# model: every TBDConfig field can be overridden too (--d_model=96, --mask_rule=token, ...)
model_overrides = {}
# ------------------------------------------------------------------------------------------------------
CONFIG_KEYS = [k for k in globals() if k not in _names_before_config | {"_names_before_config"}]   # its names
MODEL_FIELDS = {**TBDConfig.__dataclass_fields__, **GroundingConfig.__dataclass_fields__}   # the model's
MODEL_KEYS = [f for f in MODEL_FIELDS if f not in ("words", "ground_colours")]
MODEL_DEFAULTS = {**{f.name: f.default for f in MODEL_FIELDS.values()}, **reach2d.MODEL_OPTIONS}
# what --world=X changes in the config above, unless the command line sets it too (its model options, such as
# the obstacle query and the decoder, are reach2d.WORLD_OPTIONS[X])
WORLD_DEFAULTS = {"reach2d": {}, "detour": {"max_iters": 7200}}   # the detour world learns slowly
FILE_ITERS = 5400            # a --dataset run's default steps: the measured 500-4000-episode files need them


def configure(config, argv, extra_keys=()):
    """Apply --key=value overrides (sample.parse_config) to the dict `config`, the model's (extra_keys) to
    config['model_overrides'], then the world's defaults (WORLD_DEFAULTS) and a file's step budget to the
    keys the command line left alone."""
    model_defaults = {k: MODEL_DEFAULTS[k] for k in extra_keys}
    given = parse_config(config, argv, model_defaults, (__doc__, __file__))
    model = {k: v for k, v in given.items() if k not in config}
    if model:
        config["model_overrides"] = {**config["model_overrides"], **model}
    if config.get("world") in WORLD_DEFAULTS:
        config.update({k: v for k, v in WORLD_DEFAULTS[config["world"]].items() if k not in given})
    if config.get("dataset") and "max_iters" not in given:
        config["max_iters"] = FILE_ITERS


def lr_at(it):
    """Linear warmup, a constant phase, then cosine decay to min_lr at max_iters over the last decay_iters
    steps (warmup-stable-decay); decay_iters = 0 decays over all the steps after the warmup (plain cosine)."""
    return warmup_stable_decay(it, max_iters, warmup_iters, decay_iters, learning_rate, min_lr)


def setup_distributed():
    """(rank, world_size, device): from torchrun's environment, or (0, 1, pick_device(device)) alone."""
    dev = pick_device(device)
    if "RANK" not in os.environ:
        return 0, 1, dev
    rank = int(os.environ["RANK"])
    world_size = int(os.environ["WORLD_SIZE"])
    local = int(os.environ["LOCAL_RANK"])
    if dev == "cuda":
        dev = f"cuda:{local}"
        torch.cuda.set_device(dev)
    dist.init_process_group(backend="nccl" if dev.startswith("cuda") else "gloo")
    if batch_size % world_size:
        raise SystemExit(f"batch_size={batch_size} (the global batch) must be divisible by the {world_size} "
                         "processes")
    return rank, world_size, dev


def rank_rng(seed, rank, world_size):
    """An independent stream of training scenes for each of the `world_size` processes."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(world_size)[rank])


def gather(obj, world_size):
    """Every rank's obj, as a list on every rank (RNG states, so a resumed DDP run continues each stream)."""
    if world_size == 1:
        return [obj]
    out = [None] * world_size
    dist.all_gather_object(out, obj)
    return out


def is_master():
    return not dist.is_initialized() or dist.get_rank() == 0


def ckpt_path():
    """The run's checkpoint: out_dir/ckpt.pt (out_dir is a config global, set before main runs)."""
    return os.path.join(out_dir, "ckpt.pt")


def build_model_on(options, dev):
    """tbd_grounding.build_model on the device: (TBDVLA, Grounding or None)."""
    model, grounding = build_toy_model(options)
    return model.to(dev), grounding


def build_model(dev, a):
    """(model, grounding, checkpoint or None, iter_num): resumed from out_dir, or new, its dims, vocabulary
    and MinMax statistics from the dataset file `a`, or from a sample of the world's training scenes."""
    if init_from == "resume":
        if not os.path.exists(ckpt_path()):
            raise SystemExit(f"--init_from=resume: no checkpoint at {ckpt_path()} (set --out_dir to the "
                             "run's folder)")
        model, grounding, ckpt = load_checkpoint(ckpt_path(), dev)
        if not isinstance(ckpt.get("numpy_rng"), list) or "optimizer" not in ckpt:
            raise SystemExit(f"{ckpt_path()} holds no training state to resume from (was it written by "
                             "train.py?)")
        return model, grounding, ckpt, ckpt["iter_num"]
    if init_from != "scratch":
        raise SystemExit(f"init_from must be 'scratch' or 'resume', got {init_from!r}")
    if dataset:
        words = task_words(np.unique(a["task"]))
        has_goal, colours = "ground.goal" in a, tuple(str(c) for c in a.get("ground.colours", ()))
        flags = grounding_options(has_goal, "ground.agent" in a, a["observation.state"].shape[1])
        dims = {k: v for k, v in episodes.file_dims(a).items() if k not in ("D_a", "D_s")}
        options = {"words": words, "ground_colours": colours, **flags, "D_a": int(a["action"].shape[1]),
                   "D_s": int(a["observation.state"].shape[1]), **dims, **model_overrides}
        model, grounding = build_model_on(options, dev)
        cfg = model.cfg
        st, act = a["observation.state"], a["action"]
        stats = episodes.file_stats(a)                    # LeRobot's dataset stats if the file carries them
        if stats:
            model.set_stats(*lerobot_ranges(stats))
        else:
            model.set_stats(st.min(0), st.max(0), act.min(0), act.max(0))
        if is_master():
            print(f"dataset {dataset}: {len(act)} frames, {len(np.unique(a['episode_index']))} episodes, "
                  f"D_a={cfg.D_a}, D_s={cfg.D_s}, image {cfg.image_size}px, grounding labels: "
                  f"{'yes' if has_goal else 'no'}{f', colour labels: {len(colours)}' if colours else ''}")
        return model, grounding, None, 0
    options = {**reach2d.WORLD_OPTIONS[world], **({} if colour_queries else {"ground_colours": ()}),
               **model_overrides}
    model, grounding = build_model_on(options, dev)
    cfg = model.cfg
    # MinMax statistics from the training data (a sample of training scenes, not the eval seeds)
    s = reach2d.training_batch(np.random.default_rng(seed + 1), stats_samples, cfg.H_p, noise_frac, noise_std,
                               world=world)
    act = s["action"].reshape(-1, cfg.D_a)
    state = s["observation.state"]
    model.set_stats(state.min(0), state.max(0), act.min(0), act.max(0))
    return model, grounding, None, 0


def save(model, grounding, opt, it, rng, dev, world_size, meta):
    """The checkpoint: the model's arguments and weights, all training state (optimizer, every rank's
    RNGs), so that --init_from=resume continues the run as if it had never stopped, and `meta`, what the
    evaluation must know of the file (its camera). Written atomically."""
    rngs = gather(rng.bit_generator.state, world_size), gather(torch.get_rng_state(), world_size)
    cuda_rng = gather(torch.cuda.get_rng_state(dev).cpu(), world_size) if dev.startswith("cuda") else []
    if is_master():
        save_checkpoint(ckpt_path(), model, grounding, optimizer=opt.state_dict(), iter_num=it,
                        numpy_rng=rngs[0],
                        torch_rng=rngs[1], cuda_rng=cuda_rng, world_size=world_size,
                        train_config=config_snapshot(), **meta)


def evaluate(model, grounding, it, train_seconds, dev):
    """Closed-loop success on the held-out episodes; prints an EVAL line (bench.py's training curve)."""
    model.eval()
    r = run_eval(model, eval_episodes, device=dev, world=world, grounding=grounding)
    model.train()
    keys = ["success_rate", "episodes", "touched", "timeout",
            "timeout_near"] + ["obstacle"] * (world == "detour")
    print("EVAL " + json.dumps({"iter": it, "train_seconds": train_seconds, **{k: r[k] for k in keys}}),
          flush=True)
    return r


def final_evaluation(model, grounding, it, train_seconds, dev):
    """Success on the held-out seeds 0.., then on the second held-out block eval_block2.. (the defaults
    were tuned on the first block: the second checks them)."""
    t1 = time.time()
    result = evaluate(model, grounding, it, train_seconds, dev)
    print(f"eval ({time.time() - t1:.0f}s): {format_result(result)}")
    if eval_block2 >= 0:
        r2 = run_eval(model.eval(), eval_episodes, device=dev, seed_offset=eval_block2, world=world,
                      grounding=grounding)
        lo, hi = r2["ci95"]
        print(f"eval, held-out block 2 (seeds {eval_block2}-{eval_block2 + eval_episodes - 1}): success "
              f"{r2['success_rate']:.1%} (95% CI {lo:.1%}-{hi:.1%})")
        result["block2"] = r2
    return result


def metaworld_evaluation(model, grounding, a, dev):
    """A Meta-World file: success per task over both blocks of unseen configurations (metaworld_evaluate,
    EVAL_EPISODES a task), written to out_dir/eval_metaworld.json ({"test": ..., "test2": ...})."""
    from data import metaworld
    ok, why = metaworld.available()
    if not ok:
        print(f"no closed-loop evaluation: {why}")
        return None
    texts = set(str(t) for t in np.unique(a["task"]))
    tasks = tuple(t for t, text in metaworld.TASKS.items() if text in texts)
    r = {}
    for split in metaworld.EVAL_SEEDS:                    # 'test', then the second block 'test2'
        r[split] = metaworld_evaluate(TBDPolicy(model.eval(), grounding), tasks, device=dev, split=split,
                                      image_size=model.cfg.image_size,
                                      camera=str(a.get("camera", metaworld.CAMERA)))
        lo, hi = r[split]["pooled_ci95"]
        print(f"eval ({split}): mean success over {len(tasks)} Meta-World tasks "
              f"{r[split]['mean_success']:.1%} (pooled 95% CI {lo:.1%}-{hi:.1%}), "
              f"{r[split]['chunk_ms_median']:.1f} ms per chunk")
    with open(os.path.join(out_dir, "eval_metaworld.json"), "w") as f:
        json.dump(r, f, indent=2)
    return r


def make_optimizer(policy, ckpt):
    """AdamW over the policy's groups (weight decay on the matrices only), resumed from the checkpoint if
    any."""
    opt = torch.optim.AdamW(policy.get_optim_params(weight_decay), lr=learning_rate, betas=(0.9, 0.95),
                            fused=True)
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
    return opt


def get_batch(data, rng, n, cfg, dev):
    b = data.batch(rng, n) if data else reach2d.training_batch(
        rng, n, cfg.H_p, noise_frac, noise_std, random_vel_frac, labels=labels, augment_frac=augment_frac,
        rephrase_frac=rephrase_frac, filler_frac=filler_frac, prefix_frac=prefix_frac, prefix_max=prefix_max,
        prefix_noise=prefix_noise, world=world)
    return to_torch(b, dev)


def main():
    if world not in reach2d.WORLDS:
        raise SystemExit(f"--world={world!r} is not one of {reach2d.WORLDS}")
    rank, world_size, dev = setup_distributed()
    master = rank == 0
    log = print if master else (lambda *a, **k: None)
    torch.manual_seed(seed)                                   # the same initial weights on every rank
    rng = rank_rng(seed, rank, world_size)
    a = episodes.load_episodes(dataset) if dataset else None        # a dataset file, read once
    model, grounding, ckpt, iter_num = build_model(dev, a)
    torch.manual_seed(seed + rank)                            # different masks per rank from here on
    if ckpt is not None:
        if len(ckpt["numpy_rng"]) != world_size:
            raise SystemExit(f"{ckpt_path()} was written by {len(ckpt['numpy_rng'])} processes; resume it "
                             "with "
                             f"as many, not {world_size}")
        rng.bit_generator.state = ckpt["numpy_rng"][rank]
        torch.set_rng_state(ckpt["torch_rng"][rank])
        if dev.startswith("cuda") and ckpt.get("cuda_rng"):          # the masks are drawn on the device
            torch.cuda.set_rng_state(ckpt["cuda_rng"][rank], dev)
        log(f"resumed from {ckpt_path()} at iter {iter_num}")
    cfg = model.cfg
    words, task = episodes.longest_task(a) if dataset else (0, "")   # every task, before the first step
    if words > cfg.max_text:
        raise SystemExit(f"{dataset}: the task {task!r} is {words} words, more than the model's max_text="
                         f"{cfg.max_text}; train with --max_text={words} (one token per word)")
    data = episodes.EpisodeDataset(a, cfg.H_p, augment_frac, filler_frac, repoint_frac,
                                   state_noise) if dataset else None
    if data is not None and any(v != getattr(cfg, k) for k, v in data.dims.items()):
        raise SystemExit(f"{dataset} has {data.dims}, which does not match the checkpoint's model")
    meta = {"camera": str(a["camera"])} if dataset and "camera" in a else {}    # a Meta-World file's view
    if ckpt is not None and ckpt.get("camera", meta.get("camera")) != meta.get("camera"):
        raise SystemExit(f"{dataset} was recorded through camera {meta.get('camera')!r}, the checkpoint's "
                         f"file through {ckpt['camera']!r}: resume with that file")
    policy = TBDPolicy(model, grounding)                      # LeRobot's forward(batch) -> (loss, logs)
    opt = make_optimizer(policy, ckpt)
    log(f"TBD-VLA: {sum(p.numel() for p in model.parameters()) / 1e3:.0f}k parameters, prefix P={model.P}, "
        f"sequence L={model.L}, K={model.K} blocks of m={cfg.m} timesteps (B={model.B} tokens), "
        f"N_b={cfg.N_b}, device={dev}, threads={torch.get_num_threads()}"
        + (f", {world_size} processes" if world_size > 1 else ""))
    loss_fn = policy
    # DDP averages the gradients in forward's backward
    if world_size > 1:
        loss_fn = DDP(policy, device_ids=[dev] if dev.startswith("cuda") else None)
    loss_fn = torch.compile(loss_fn) if torch_compile else loss_fn    # the uncompiled model is saved
    on = "cuda" if dev.startswith("cuda") else "cpu" if dev == "cpu" and cpu_bf16 else None
    autocast = torch.autocast(on, dtype=torch.bfloat16) if on else nullcontext()     # weights stay fp32
    toy = not dataset or str(a.get("world", "")) == "reach2d"      # held-out scenes to test it on
    closed_loop = master and eval_episodes > 0 and toy
    probing = master and probe_scenes > 0 and toy
    t0, t_last, start_iter, eval_time = time.time(), time.time(), iter_num, 0.0   # eval_time: not training

    model.train()
    while iter_num < max_iters:
        for g in opt.param_groups:
            g["lr"] = lr_at(iter_num)
        batch = get_batch(data, rng, batch_size // world_size, cfg, dev)
        with autocast:
            loss, logs = loss_fn(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        opt.step()
        iter_num += 1
        if iter_num % log_interval == 0 or iter_num == max_iters:
            el = time.time() - t0
            eta = el / max(1, iter_num - start_iter) * (max_iters - iter_num)
            g = f" ground {logs['ground_loss']:.3f}" if "ground_loss" in logs else ""
            ms = 1000 * (time.time() - t_last) / log_interval
            t1 = time.time()
            miss = grounding_misses(model, grounding, range(probe_scenes), dev, world) if probing else None
            eval_time += time.time() - t1
            probe = f" | goal miss {miss['goal']:.0%}, any word {miss['word']:.0%}" if miss else ""
            blocks = " ".join(f"{v:.2f}" for v in logs["block_loss"])
            log(f"step {iter_num:5d}/{max_iters} | loss {logs['loss']:.3f} (action "
                f"{logs['action_loss']:.3f}{g}; per block {blocks}) | lr {lr_at(iter_num - 1):.2e} | "
                f"{ms:.0f} ms/step | elapsed {el:.0f}s | ETA {eta:.0f}s{probe}",
                flush=True)
            t_last = time.time()
        if iter_num % ckpt_interval == 0 or iter_num == max_iters:
            save(model, grounding, opt, iter_num, rng, dev, world_size, meta)
        if closed_loop and eval_interval and iter_num % eval_interval == 0 and iter_num < max_iters:
            t1 = time.time()
            evaluate(model, grounding, iter_num, t1 - t0 - eval_time, dev)
            eval_time += time.time() - t1
    log(f"trained {iter_num} steps in {time.time() - t0:.0f}s; checkpoint {ckpt_path()}")
    seconds = time.time() - t0 - eval_time
    result = final_evaluation(model, grounding, iter_num, seconds, dev) if closed_loop else None
    if master and eval_episodes > 0 and dataset and str(a.get("world", "")) == "metaworld":
        result = metaworld_evaluation(model, grounding, a, dev)
    if world_size > 1:
        dist.barrier()
        dist.destroy_process_group()
    return model, result


def config_snapshot():
    g = globals()
    return {k: g[k] for k in CONFIG_KEYS}


if __name__ == "__main__":
    cfg_dict = {k: globals()[k] for k in CONFIG_KEYS}
    configure(cfg_dict, sys.argv[1:], extra_keys=MODEL_KEYS)
    globals().update(cfg_dict)
    main()
