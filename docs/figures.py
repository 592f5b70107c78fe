"""Draw the pictures of docs/: the attention mask of the doubled layout, and the training curve.

    python docs/figures.py            # writes docs/mask.png (the default config's layout)
    python docs/figures.py --P=6 --K=3 --B=2 --out=/tmp/mask.png   # a small layout, easier to read
    python docs/figures.py --curve=runs/s0.log,runs/s1.log --curve_labels="seed 0,seed 1"   # the curve
    python docs/figures.py --curve_table=docs/training_curve.json      # the same from a table of its points
    python docs/figures.py --latency_table=runs/latency.json      # docs/latency.png (bench.py --part=latency)

A curve is read from the EVAL lines of `python train.py --eval_interval=300` logs (success on the held-out
seeds against training steps). The rollout GIFs come from `sample.py --gif`;
the latency GIF runs naive switching and RTC side by side on the same episodes:

    python docs/figures.py --latency_gif=runs/detour/ckpt.pt --world=detour --latency=4 --gif_seeds=0,1
    python docs/figures.py --continuity=runs/s0/ckpt.pt --world=reach2d --latency=4 --seed=0  # continuity.png
"""
import json
import os
import sys
import types

from PIL import Image, ImageDraw, ImageFont

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tbd_vla import TBDConfig, block_diffusion_mask, prompt_layout  # noqa: E402

FONT = ImageFont.load_default(size=13)      # the default size runs words together


def draw_on(img):
    """An ImageDraw whose text uses FONT."""
    d = ImageDraw.Draw(img)
    d.font = FONT
    return d


REGIONS = (("prefix", (70, 110, 170)), ("clean", (60, 150, 90)), ("noisy", (200, 110, 50)))


def draw_mask(P, K, B, path, cell=None):
    """The mask as an L x L picture: row = query, column = key; a filled cell may attend. Each region
    (prefix, clean stream, noisy stream) has its colour, block slots are outlined."""
    mask = block_diffusion_mask(P, K, B)
    L = mask.shape[0]
    cell = cell or max(3, 600 // L)
    margin = 70
    img = Image.new("RGB", (margin + L * cell + 10, margin + L * cell + 10), "white")
    d = draw_on(img)
    region = lambda i: 0 if i < P else 1 if i < P + K * B else 2
    for q in range(L):
        for k in range(L):
            if mask[q, k]:
                rgb = REGIONS[region(k)][1]
                x, y = margin + k * cell, margin + q * cell
                d.rectangle([x, y, x + cell - 1, y + cell - 1], fill=rgb)
    edges = [P + j * B for j in range(2 * K + 1)]
    for e in edges:                                   # block-slot boundaries
        at = margin + e * cell
        d.line([(at, margin), (at, margin + L * cell)], fill=(180, 180, 180), width=1)
        d.line([(margin, at), (margin + L * cell, at)], fill=(180, 180, 180), width=1)
    for (name, rgb), (a, b) in zip(REGIONS, ((0, P), (P, P + K * B), (P + K * B, L))):
        mid = margin + (a + b) * cell // 2
        d.text((mid - 3 * len(name), margin - 30), name, fill=rgb)      # key regions, along the top
        d.text((4, mid - 5), name, fill=rgb)                            # query regions, down the side
    names = ["s"] + [f"x0[{j}]" for j in range(K - 1)] + [f"xt[{j}]" for j in range(K)]
    for j, name in enumerate(names):                  # what each block slot holds (temporal_shift)
        d.text((margin + (P + j * B) * cell + 2, margin - 14), name, fill="black")
    d.text((margin, 4), f"block_diffusion_mask(P={P}, K={K}, B={B}): row = query, column = key,",
           fill="black")
    d.text((margin, 20), "filled = may attend; s = the anchor block", fill="black")
    img.save(path)
    return L


def read_curves(logs, labels):
    """{label: [(step, success), ...]} from the EVAL lines of train.py logs (--eval_interval=N)."""
    names = labels.split(",") if labels else [os.path.splitext(os.path.basename(log))[0] for log in logs]
    if len(names) != len(logs):
        raise SystemExit(f"--curve_labels names {len(names)} curves for {len(logs)} logs")
    curves = {}
    for name, log in zip(names, logs):
        evals = [json.loads(line[5:]) for line in open(log) if line.startswith("EVAL ")]
        if not evals:
            raise SystemExit(f"{log} has no EVAL lines (train with --eval_interval=300)")
        curves[name] = [(e["iter"], e["success_rate"]) for e in evals]
    return curves


def draw_curve(curves, path, title, W=640, H=400):
    """Success against training steps, one line per run {label: [(step, success), ...]}, a 98% guide."""
    runs = {name: [(0, 0.0)] + [tuple(p) for p in points] for name, points in curves.items()}
    x_max = max(step for run in runs.values() for step, _ in run)
    img = Image.new("RGB", (W, H), "white")
    d = draw_on(img)
    x0, y0, x1, y1 = 110, 40, W - 50, H - 60       # margins for the y label, "100%" and the guide's label
    px = lambda step: x0 + (x1 - x0) * step / x_max
    py = lambda s: y1 - (y1 - y0) * s
    d.rectangle([x0, y0, x1, y1], outline="black")
    for s in (0.0, 0.25, 0.5, 0.75, 1.0):
        d.text((x0 - 42, py(s) - 7), f"{s:.0%}", fill="black")
    tick = 600 if x_max > 2400 else 300
    for step in range(0, x_max + 1, tick):
        d.text((px(step) - 12, y1 + 6), str(step), fill="black")
    d.text(((x0 + x1) // 2 - 40, y1 + 26), "training step", fill="black")
    d.text((8, (y0 + y1) // 2 - 7), "success", fill="black")
    d.line([(x0, py(0.98)), (x1, py(0.98))], fill=(180, 180, 180))
    d.text((x1 + 6, py(0.98) - 7), "98%", fill=(120, 120, 120))           # outside the box: never covered
    colours = [(70, 110, 170), (200, 110, 50), (60, 150, 90), (150, 60, 150), (40, 40, 40), (190, 60, 60)]
    for i, (name, run) in enumerate(runs.items()):
        rgb = colours[i % len(colours)]
        d.line([(px(step), py(s)) for step, s in run], fill=rgb, width=2)
        d.text((x1 - 90, y1 - 20 - 16 * (len(runs) - 1 - i)), name, fill=rgb)   # legend, bottom right
    d.text((x0, 12), title, fill="black")
    img.save(path)


def draw_latency_gif(ckpt, path, seeds, latency, world="detour", scale=6):
    """Naive switching (left) and RTC (right) under `latency` steps of delay, the same episodes side by side,
    one frame per environment step. White: the path so far. A new chunk is planned `latency` steps before the
    queue runs out, and drawn from where the agent is then: grey, its first `latency` timesteps, which the
    agent executes from the previous chunk meanwhile; orange, the H_a timesteps it executes after them. Under
    RTC the grey
    dots are in-painted (hard-frozen to the executed actions, paper Sec. on real-time chunking), so they lie
    on
    the white path and the new plan starts where the agent is; under naive switching they were decoded freely.
    Returns, per rule, the largest distance between a grey dot and the position the agent actually had
    then."""
    import numpy as np
    from data import reach2d
    from policy import TBDPolicy
    from sample import load_checkpoint, to_batch
    model, grounding, _ = load_checkpoint(ckpt)
    model.eval()
    size = reach2d.IMG * scale
    to_px = lambda xy: ((xy[0] + 1) / 2 * size, (1 - xy[1]) / 2 * size)
    frames, gaps = [], {"naive": 0.0, "rtc": 0.0}
    for seed in seeds:
        runs = []
        for mode in ("naive", "rtc"):
            env = reach2d.Reach2D(world=world)
            runs.append(dict(mode=mode, env=env, obs=env.reset(int(seed)), done=False, status="",
                             trail=[env.pos.copy()],
                             policy=TBDPolicy(model, grounding, latency=latency, rtc=mode), plan=None))
        while not all(r["done"] for r in runs):
            panels = []
            for r in runs:
                env, pol = r["env"], r["policy"]
                if not r["done"]:
                    before = pol.last_chunk()
                    action = pol.select_action(to_batch([r["obs"]], "cpu"))[0].numpy()
                    chunk = pol.last_chunk()
                    if chunk is not before:                  # a new chunk, planned where the agent is now
                        start = chunk["start"]
                        # [H, D_a]
                        plan = r["trail"][-1] + np.cumsum(chunk["actions"][0].float().numpy(), 0)
                        r["plan"] = (plan[:start], plan[start: start + pol.H_a])
                        r["check"] = (len(r["trail"]), plan[:start])
                    r["obs"], _, terminated, truncated, info = env.step(action)
                    r["trail"].append(env.pos.copy())
                    t1, prefix = r.get("check", (0, []))
                    # the queued prefix has been walked
                    if len(prefix) and len(r["trail"]) == t1 + len(prefix):
                        walked = np.array(r["trail"][t1:])                      # [start, D_a]
                        gaps[r["mode"]] = max(gaps[r["mode"]], float(np.abs(prefix - walked).max()))
                    r["done"] = terminated or truncated
                    if r["done"]:
                        failed = "touched a distractor" if info["touched_distractor"] else "timeout"
                        failed = "obstacle hit" if info.get("hit_obstacle") else failed
                        r["status"] = "success" if info["is_success"] else failed
                img = Image.fromarray(r["obs"]["observation.image"]).resize((size, size), Image.NEAREST)
                d = draw_on(img)
                for xy in r["trail"]:
                    x, y = to_px(xy)
                    d.ellipse([x - 1, y - 1, x + 1, y + 1], fill=(255, 255, 255))
                if r["plan"] is not None:
                    for part, rgb in zip(r["plan"], ((150, 150, 150), (255, 140, 0))):
                        for xy in part:
                            x, y = to_px(xy)
                            d.ellipse([x - 2, y - 2, x + 2, y + 2], outline=rgb)
                d.text((2, 2),
                       f"{'RTC' if r['mode'] == 'rtc' else 'naive'}, latency {latency}  t={env.t}  "
                       f"{r['status']}",
                       fill=(255, 255, 255))
                panels.append(img)
            frame = Image.new("RGB", (2 * size + 4, size), "white")
            frame.paste(panels[0], (0, 0))
            frame.paste(panels[1], (size + 4, 0))
            frames.append(frame)
        frames.extend([frames[-1]] * 8)                      # hold each episode's end
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=150, loop=0)
    # per rule: the largest distance of a re-plan's first `latency` planned positions from the path
    return gaps


def continuity_traces(ckpt, seed, latency, world="reach2d", H_a=8, rules=("naive", "rtc")):
    """{rule: (actions [T, D_a], boundaries)}: one held-out episode under each rule at `latency`, through
    sample.evaluate (the steps at which a new chunk's first action runs are its boundaries)."""
    from policy import TBDPolicy
    from sample import evaluate, load_checkpoint
    model, grounding, _ = load_checkpoint(ckpt)
    out = {}
    for rule in rules:
        outcomes = {}
        evaluate(TBDPolicy(model.eval(), grounding, H_a=H_a, latency=latency, rtc=rule), [seed],
                 outcomes=outcomes,
                 world=world)
        out[rule] = (outcomes["actions"][0], outcomes["boundaries"])
    return out


def draw_continuity(traces, path, title, W=640, panel=170):
    """One panel per rule: each action component against the step, a grey line where a new chunk takes
    over (its first executed action), so a jump at a chunk boundary shows as a step at a grey line."""
    img = Image.new("RGB", (W, 30 + len(traces) * (panel + 40)), "white")
    d = draw_on(img)
    d.text((60, 6), title, fill="black")
    T = max(len(a) for a, _ in traces.values())
    top = max(float(abs(a).max()) for a, _ in traces.values()) or 1.0
    for k, (rule, (actions, boundaries)) in enumerate(traces.items()):
        x0, y0, x1 = 60, 48 + k * (panel + 40), W - 20
        y1 = y0 + panel
        px = lambda t: x0 + (x1 - x0) * t / max(1, T - 1)
        py = lambda v: (y0 + y1) / 2 - (y1 - y0) / 2 * v / top
        d.rectangle([x0, y0, x1, y1], outline="black")
        for b in boundaries:
            if b < len(actions):
                d.line([(px(b), y0), (px(b), y1)], fill=(200, 200, 200))
        for i, rgb in enumerate(((70, 110, 170), (200, 110, 50))[:actions.shape[1]]):
            d.line([(px(t), py(v)) for t, v in enumerate(actions[:, i])], fill=rgb, width=2)
        name = {"rtc": "RTC (hard in-painting)", "none": "no RTC (the stale chunk)"}.get(rule, rule)
        d.text((x0, y0 - 18), f"{name}: action x (blue), "
               "y (orange); grey: a new chunk takes over", fill="black")
        d.text((x0 - 50, py(top) - 7), f"{top:.3f}", fill="black")
        d.text((x0 - 50, py(-top) - 7), f"{-top:.3f}", fill="black")
        d.text((x1 - 40, y1 + 4), f"step {T - 1}", fill="black")
    img.save(path)


def draw_latency(table, path, size=(520, 360)):
    """Success against latency, one line per mode, each point with its 95% Wilson interval: the table
    that `python experiments/bench.py --part=latency --plot=F` writes (world, seeds, episodes per point,
    successes)."""
    from sample import wilson_interval
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    img = Image.new("RGB", size, "white")
    d = draw_on(img)
    x0, y0, x1, y1 = 115, 50, size[0] - 20, size[1] - 50
    d.rectangle([x0, y0, x1, y1], outline="black")
    successes = {int(L): counts for L, counts in table["successes"].items()}
    n = table["episodes"]
    Ls = sorted(successes)
    px = lambda L: x0 + (x1 - x0) * (L - Ls[0]) / max(1, Ls[-1] - Ls[0])
    py = lambda s: y1 - (y1 - y0) * s
    for s in (0, 0.25, 0.5, 0.75, 1):
        d.text((x0 - 42, py(s) - 7), f"{s:.0%}", fill="black")
    for L in Ls:
        d.text((px(L) - 3, y1 + 6), str(L), fill="black")
    d.text(((x0 + x1) // 2 - 50, y1 + 24), "latency (steps)", fill="black")
    d.text((8, (y0 + y1) // 2 - 7), "success", fill="black")
    seeds = ", ".join(str(s) for s in table["seeds"])
    d.text((x0, 8), f"{table['world']}: success against latency, training seeds {seeds}", fill="black")
    d.text((x0, 26), f"{n} episodes a point, 95% Wilson intervals", fill="black")
    colours = ((200, 40, 40), (230, 150, 0), (30, 120, 220))
    for i, (name, rgb) in enumerate(zip(table["rows"], colours)):
        d.line([(px(L), py(successes[L][i] / n)) for L in Ls], fill=rgb, width=2)
        for L in Ls:
            low, high = wilson_interval(successes[L][i], n)
            d.line([(px(L) + 2 * (i - 1), py(low)), (px(L) + 2 * (i - 1), py(high))], fill=rgb, width=1)
        d.text((x0 + 8, y1 - 52 + 15 * i), name, fill=rgb)               # legend, bottom left
    img.save(path)


# ---- config (python docs/figures.py --key=value) ------------------------------------------------------
CONFIG = dict(
    P=sum(n for _, n in prompt_layout(TBDConfig())),   # the mask: the prefix length (default config)
    K=TBDConfig().H_p // TBDConfig().m,                  # its blocks
    B=TBDConfig().m * TBDConfig().D_a,                   # tokens per block
    out="",                  # default: docs/mask.png, or docs/training_curve.png with --curve
    curve="",                # comma-separated train.py logs: draw the training curve instead
    curve_labels="",         # --curve: a legend name per log, comma-separated (default: the file names)
    curve_table="",          # or a JSON {"title": ..., "curves": {label: [[step, success], ...]}}
    curve_title="success on held-out seeds 0-199 against training steps",   # --curve: the title
    latency_gif="",          # a checkpoint: draw docs/latency.gif (naive against RTC) instead
    world="detour",          # --latency_gif, --continuity: the world
    latency=4,               # --latency_gif, --continuity: the delay, in environment steps
    latency_table="",        # bench.py --part=latency's runs/latency.json: draw docs/latency.png instead
    continuity="",           # a checkpoint: draw docs/continuity.png (one episode's actions, naive and RTC)
    seed=0,                  # --continuity: the held-out episode seed
    rules="naive,rtc",       # --continuity: the rules, one panel each (none, naive, rtc)
    gif_seeds="0,1",         # --latency_gif: comma-separated held-out episode seeds
)
# ------------------------------------------------------------------------------------------------------------


def main(argv=None):
    from sample import parse_config
    config = dict(CONFIG)
    parse_config(config, sys.argv[1:] if argv is None else argv, script=(__doc__, __file__))
    a = types.SimpleNamespace(**config)
    here = os.path.dirname(os.path.abspath(__file__))
    if a.latency_gif:
        out = a.out or os.path.join(here, "latency.gif")
        draw_latency_gif(a.latency_gif, out, [int(x) for x in a.gif_seeds.split(",")], a.latency, a.world)
        print(f"wrote {out}")
        return
    if a.continuity:
        out = a.out or os.path.join(here, "continuity.png")
        traces = continuity_traces(a.continuity, a.seed, a.latency, a.world, rules=a.rules.split(","))
        title = f"{a.world}, held-out episode {a.seed}, latency {a.latency}, H_a = 8: the executed actions"
        draw_continuity(traces, out, title)
        print(f"wrote {out}")
        return
    if a.latency_table:
        out = a.out or os.path.join(here, "latency.png")
        draw_latency(json.load(open(a.latency_table)), out)
        print(f"wrote {out}")
        return
    if a.curve or a.curve_table:
        out = a.out or os.path.join(here, "training_curve.png")
        if a.curve_table:
            table = json.load(open(a.curve_table))
            draw_curve(table["curves"], out, table["title"])
        else:
            draw_curve(read_curves(a.curve.split(","), a.curve_labels), out, a.curve_title)
        print(f"wrote {out}")
        return
    out = a.out or os.path.join(here, "mask.png")
    L = draw_mask(a.P, a.K, a.B, out)
    print(f"wrote {out} (L = {L})")


if __name__ == "__main__":
    main()
