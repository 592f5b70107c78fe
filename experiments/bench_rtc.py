"""The real-time chunking diagnosis of bench.py (`python experiments/bench.py --part=rtc_diagnosis`): where
RTC loses to naive switching, by how far each executed action lies from the expert's, position by position in
its chunk. The latency table itself, with continuity at chunk boundaries, is bench.py's part latency.
"""
import numpy as np

from data import reach2d
from bench_speed import grounding_of
from policy import TBDPolicy
from sample import to_batch


# ---- 2a. where real-time chunking loses: the executed actions against the expert, by position in the chunk
# ----
def rtc_trace(args, model, seeds, latency, rtc):
    """Closed loop on `seeds` with rtc at `latency`: each executed action's distance to the clean expert's
    action from the same state, by how many steps after its chunk took over it ran, and each episode's end
    ('parked': a timeout at rest within two target radii of the goal's centre)."""
    envs = [reach2d.Reach2D(world=args.world) for _ in seeds]
    obs = [env.reset(int(s)) for env, s in zip(envs, seeds)]
    policy = TBDPolicy(model, grounding_of(model), H_a=args.latency_H_a, latency=latency, rtc=rtc,
                       **args.decode)
    done = [False] * len(envs)
    err = {}                                                # position in the chunk -> [distances]
    ends = [None] * len(envs)
    t = 0
    while not all(done):
        actions = policy.select_action(to_batch(obs, args.device)).float().cpu().numpy()
        pos = t % policy.H_a                    # every chunk runs H_a actions: 0 is a new chunk's first
        for i, env in enumerate(envs):
            if done[i]:
                continue
            err.setdefault(pos, []).append(float(np.linalg.norm(actions[i] - env.expert())))
            obs[i], _, term, trunc, info = env.step(actions[i])
            if term or trunc:
                done[i] = True
                near = np.linalg.norm(env.goal - env.pos) < 2 * reach2d.R_TARGET   # at rest, short of it?
                parked = near and np.linalg.norm(env.vel) < reach2d.V_STOP
                touched = "touched" if info["touched_distractor"] else "parked" if parked else "timeout"
                ends[i] = "success" if info["is_success"] else touched
        t += 1
    return err, ends


def part_rtc_diagnosis(args):
    """At each latency, naive switching against RTC on the same checkpoints and seeds: success, how failures
    end, and the executed actions' distance to the expert by position in the chunk (0: the first action of a
    new chunk, after the `latency` actions that ran while it was computed)."""
    models = [m for m in map(args.default_model, args.seeds) if m is not None]
    H = args.latency_H_a
    print(f"\n### Where RTC loses to naive switching ({args.world}, H_a = {H}, training seeds {args.seeds}, "
          f"{args.episodes} episodes each; action error: mean distance to the expert's action, arena "
          "units)\n")
    positions = " ".join(map(str, range(H)))
    print(f"| latency | rule | success | timeouts (at rest within 2 target radii) / touched | error at chunk "
          f"positions {positions} |")
    print("|---|---|---|---|---|")
    for L in [L for L in args.latencies if L > 0]:
        for rtc in ("naive", "rtc"):
            errs = {}
            ends = []
            for m in models:
                e, en = rtc_trace(args, m, list(range(args.episodes)), L, rtc)
                ends += en
                for k, v in e.items():
                    errs.setdefault(k, []).extend(v)
            row = " ".join(f"{np.mean(errs[k]):.4f}" for k in range(H) if k in errs)
            parked = ends.count("parked")
            ended = f"{ends.count('timeout') + parked} ({parked}) / {ends.count('touched')}"
            print(f"| {L} | {rtc} | {ends.count('success') / len(ends):.1%} | {ended} | {row} |", flush=True)


PARTS = {"rtc_diagnosis": part_rtc_diagnosis}
