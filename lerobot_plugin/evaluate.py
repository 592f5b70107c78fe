"""Evaluate a LeRobot checkpoint in Reach2D through its saved processors, as LeRobot would run it.

    python lerobot_plugin/evaluate.py --path=out/checkpoints/last/pretrained_model
    python lerobot_plugin/evaluate.py --path=... --episodes=200 --seed_offset=10000 --json=eval.json

Any policy type LeRobot knows (tbd_vla once the plugin is installed, act, diffusion, ...): the policy
from `from_pretrained`, its pre- and postprocessors from `make_pre_post_processors(config,
pretrained_path=...)`; each step the observation goes through the preprocessor, `select_action`
and the postprocessor. The episodes and the success count are sample.evaluate's, the same as for
train.py's checkpoints. Run it from the repository's root, in the LeRobot venv.
"""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository

from sample import evaluate, parse_config, wilson_interval  # noqa: E402

# ---- config ------------------------------------------------------------------------------------------
path = ""                    # a pretrained_model folder that lerobot-train wrote
episodes = 200
seed_offset = 0              # held-out seeds seed_offset..seed_offset+episodes-1 (10000: block 2)
world = "reach2d"
json_out = ""                # also write the result here
# ------------------------------------------------------------------------------------------------------


class Processed:
    """A LeRobot policy between its processors, with the methods sample.evaluate calls. Images come
    as LeRobot's environments give them to a policy: float [N, 3, H, W] in [0, 1]."""

    def __init__(self, policy, preprocessor, postprocessor):
        self.policy = policy
        self.pre = preprocessor
        self.post = postprocessor

    def reset(self):
        self.policy.reset()

    def last_chunk(self):
        runtime = getattr(self.policy, "runtime", None)             # tbd_vla's: passes per chunk
        return runtime.last_chunk() if runtime is not None else None

    @torch.no_grad()
    def select_action(self, batch):
        batch = dict(batch)
        for k in [k for k in batch if k.startswith("observation.image")]:
            batch[k] = batch[k].permute(0, 3, 1, 2).float() / 255     # [N, H, W, 3] -> [N, 3, H, W]
        return self.post(self.policy.select_action(self.pre(batch)))


def load(directory, device="cpu"):
    """(policy, preprocessor, postprocessor) of a pretrained_model folder."""
    import lerobot.utils.import_utils as imports
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    imports.register_third_party_plugins()                       # tbd_vla, if the plugin is installed
    config = PreTrainedConfig.from_pretrained(directory)
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(directory, config=config)
    pre, post = make_pre_post_processors(config, pretrained_path=directory,
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return Processed(policy.eval(), pre, post)


def main(argv=None):
    args = {k: globals()[k] for k in ("path", "episodes", "seed_offset", "world", "json_out")}
    parse_config(args, sys.argv[1:] if argv is None else argv, script=(__doc__, __file__))
    if not args["path"]:
        raise SystemExit("--path=<a pretrained_model folder> is required")
    runner = load(args["path"])
    seeds = list(range(args["seed_offset"], args["seed_offset"] + args["episodes"]))
    outcomes = {}
    wins, _ = evaluate(runner, seeds, outcomes=outcomes, world=args["world"])
    lo, hi = wilson_interval(wins, len(seeds))
    r = {"path": args["path"], "success_rate": wins / len(seeds), "successes": wins, "episodes": len(seeds),
         "ci95": [lo, hi], "seeds": [seeds[0], seeds[-1]], "world": args["world"],
         **{k: len(outcomes.get(k, [])) for k in ("touched", "timeout", "obstacle")}}
    print(f"{args['path']}: success {r['success_rate']:.1%} over {len(seeds)} episodes (seeds {seeds[0]}-"
          f"{seeds[-1]}, 95% CI {lo:.1%}-{hi:.1%}), touched {r['touched']}, timeout {r['timeout']}")
    if args["json_out"]:
        with open(args["json_out"], "w") as f:
            json.dump(r, f, indent=2)
    return r


if __name__ == "__main__":
    main()
