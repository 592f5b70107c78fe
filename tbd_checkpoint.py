"""Checkpoints, one format for every writer: train.py's ckpt.pt and TBDPolicy.save_pretrained's
folder (config.json and model.pt). Each records the model's class and full config, the grounding
part's (or None), and the weights with the MinMax statistics; a reload needs nothing else.

    save_checkpoint(path, model, grounding, **training_state)    # atomically, plain types only
    model, grounding, ckpt = load_checkpoint(path)                # weights_only=True
    policy = load_pretrained(directory)                           # TBDPolicy.from_pretrained

load_checkpoint and load_pretrained each read both (a file: train.py's; a folder: save_pretrained's)
and refuse the plugin's LeRobot folders by name.

Older files (formats 2 and 3 held one flat config of the method, the grounding part and the
variants) are converted when read, with a warning that names the command that converts them once:

    python tbd_checkpoint.py OLD.pt NEW.pt      # or a save_pretrained folder: OLD_DIR NEW_DIR

a field this code no longer has is refused by name.
"""
import json
import os
import sys
import warnings

import torch

from tbd_variants import DEFAULTS
from tbd_grounding import GroundingConfig, compose, split_options
from tbd_vla import TBDConfig

FORMAT_VERSION = 4      # 4: the class and the config of each part; 3: one flat config
RETIRED = {"commit_noise": 0.0, "first_commit": 0, **DEFAULTS}   # no-ops of fields no config has


def atomic_save(obj, path):
    """torch.save (or, for a str, the text) to a temp file, fsync, then rename over path: a crash
    never leaves half a file."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        if isinstance(obj, str):
            f.write(obj.encode())
        else:
            torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def describe(model, grounding=None):
    """{class, config, grounding}: what builds the model again (plain types)."""
    part = None if grounding is None else {"class": type(grounding).__name__,
                                           "config": grounding.cfg.to_dict()}
    return {"class": type(model).__name__, "config": model.cfg.to_dict(), "grounding": part}


def from_flat(args, where):
    """A format-2/3 config (one dict of every class's fields) -> describe()'s record. A retired
    option at another value than its no-op is refused: this code cannot honour it."""
    kept = {k: v for k, v in args.items() if k not in RETIRED}
    changed = [f"{k}={args[k]!r}" for k in RETIRED if k in args and args[k] != RETIRED[k]]
    if changed:
        raise ValueError(f"{where}: its config sets {changed}, options this code no longer has as "
                         "config fields (mode_window and temperature are decoding options now: pass "
                         "them to sample.py or TBDPolicy)")
    cfg, g = split_options(kept)
    part = {"class": "Grounding", "config": g.to_dict()} if g.on() else None
    return {"class": "TBDVLA", "config": cfg.to_dict(), "grounding": part}


def warn_old(path, version):
    warnings.warn(f"{path} is a format-{version} checkpoint, converted as it is read; convert it once "
                  f"with `python tbd_checkpoint.py {path} NEW`", stacklevel=3)


def convert(old, new):
    """Write the checkpoint (train.py's file, or a save_pretrained folder) at `old` again at `new`,
    in this format: the same weights, each part's class and config; the training state kept."""
    if kind_of(old) == "pretrained":
        save_pretrained(load_pretrained(old), new)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model, grounding, ckpt = load_checkpoint(old)
    extra = {k: v for k, v in ckpt.items() if k not in ("format_version", "class", "config",
                                                         "grounding", "model")}
    save_checkpoint(new, model, grounding, **extra)


def build(record, where):
    """(model, grounding or None) of describe()'s record (tbd_grounding.compose); a class this code
    does not have is refused by name."""
    part = record.get("grounding") or {"class": "Grounding", "config": {}}
    if record.get("class") != "TBDVLA" or part.get("class") != "Grounding":
        raise ValueError(f"{where} holds a {record.get('class')!r} model with a "
                         f"{part.get('class')!r} part; this code builds TBDVLA with Grounding")
    return compose(TBDConfig.from_dict(record["config"]), GroundingConfig.from_dict(part["config"]))


def load_weights(model, state, path):
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path} does not match its model config: {str(e)[:300]}") from None


def save_checkpoint(path, model, grounding=None, **extra):
    """{format_version, class, config, grounding, model (the weights), **extra}, atomically."""
    atomic_save({"format_version": FORMAT_VERSION, **describe(model, grounding),
                 "model": model.state_dict(), **extra}, path)


def kind_of(path):
    """'train' (train.py's ckpt.pt), 'pretrained' (a save_pretrained folder), 'lerobot' (the
    plugin's LeRobot folder, config.json with model.safetensors) or None (nothing there)."""
    if os.path.isfile(path):
        return "train"
    if os.path.isfile(os.path.join(path, "model.pt")):
        return "pretrained"
    if os.path.isfile(os.path.join(path, "model.safetensors")):
        return "lerobot"
    return None


def refuse_lerobot(path):
    raise ValueError(f"{path} is a LeRobot checkpoint of the plugin (model.safetensors): load it with "
                     "lerobot_policy_tbd_vla.TBDVLAPolicy.from_pretrained, in the LeRobot venv "
                     "(lerobot_plugin/venv.sh)")


def load_checkpoint(path, device="cpu"):
    """(model, grounding or None, checkpoint dict) with weights_only=True, of train.py's ckpt.pt or
    a save_pretrained folder (its dict then holds 'policy', the options). Refuses pickled objects,
    corrupt files, unknown classes, weights that do not match and the plugin's LeRobot folders;
    reads formats 2 and 3 too."""
    kind = kind_of(path)
    if kind is None:
        raise FileNotFoundError(f"{path}: no train.py checkpoint, nor a folder with config.json and "
                                "model.pt")
    if kind == "lerobot":
        refuse_lerobot(path)
    if kind == "pretrained":
        policy = load_pretrained(path, device)
        return policy.model, policy.grounding, {"format_version": FORMAT_VERSION,
                                                "policy": policy.options}
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:
        raise ValueError(f"cannot load checkpoint {path}: it is corrupt or holds objects other "
                         f"than plain types and tensors ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:200]})") from None
    version = ckpt.get("format_version") if isinstance(ckpt, dict) else type(ckpt).__name__
    if version in (2, 3):
        warn_old(path, version)
        ckpt.update(from_flat(ckpt.pop("model_args"), path))
        if version == 2:
            ckpt["model"]["stats_set"] = torch.tensor(True)       # train.py always set them
    elif version != FORMAT_VERSION:
        raise ValueError(f"checkpoint {path} has format_version {version!r}; this code reads "
                         f"versions 2 to {FORMAT_VERSION}")
    model, grounding = build(ckpt, path)
    load_weights(model.to(device), ckpt["model"], path)
    return model, grounding, ckpt


def save_pretrained(policy, directory):
    """directory/config.json (the model's record and the policy's options) and model.pt (the
    weights and statistics, weights_only loadable), each written atomically."""
    config = {"format_version": FORMAT_VERSION, "type": policy.name,
              **describe(policy.model, policy.grounding), "policy": policy.options}
    atomic_save(policy.model.state_dict(), os.path.join(directory, "model.pt"))
    atomic_save(json.dumps(config, indent=2), os.path.join(directory, "config.json"))


def load_pretrained(directory, device="cpu"):
    """The TBDPolicy that save_pretrained wrote into directory (format 3 too), or, given train.py's
    ckpt.pt, a TBDPolicy of its model with the default options."""
    from policy import TBDPolicy
    kind = kind_of(directory)
    if kind == "train":
        model, grounding, _ = load_checkpoint(directory, device)
        return TBDPolicy(model.eval(), grounding)
    if kind is None:
        raise FileNotFoundError(f"{directory}: no train.py checkpoint, nor a folder with config.json "
                                "and model.pt")
    if kind == "lerobot":
        refuse_lerobot(directory)
    path = os.path.join(directory, "config.json")
    try:
        with open(path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {path}: {e}") from None
    version = config.get("format_version") if isinstance(config, dict) else None
    if version == 3:
        warn_old(directory, version)
        config.update(from_flat(config.pop("model"), path))
    elif version != FORMAT_VERSION:
        raise ValueError(f"{path} is not a TBD-VLA policy of format 3 or {FORMAT_VERSION}")
    model, grounding = build(config, path)
    weights = os.path.join(directory, "model.pt")
    load_weights(model, torch.load(weights, map_location="cpu", weights_only=True), weights)
    return TBDPolicy(model.to(device).eval(), grounding, **config["policy"])


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: python tbd_checkpoint.py OLD NEW   (a train.py checkpoint or a "
                         "save_pretrained folder, written again in format " f"{FORMAT_VERSION})")
    convert(sys.argv[1], sys.argv[2])
    print(f"wrote {sys.argv[2]} (format {FORMAT_VERSION})")
