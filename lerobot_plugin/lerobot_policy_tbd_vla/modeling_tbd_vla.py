"""TBDVLAPolicy: tbd_vla.TBDVLA with tbd_grounding.py's part, and policy.py's runtime (batches, the
action queue, real-time chunking) behind LeRobot's PreTrainedPolicy, so that make_policy,
lerobot-train and from_pretrained build, train and load it.

The processors normalize (processor_tbd_vla.py); the model's own MinMax ranges stay [-1, 1], so
there is one set of ranges, the processors'. The model's checks still run on what arrives: a batch
that is clearly not MIN_MAX-normalized is refused with the space it fits.
"""
import os

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from tbd_grounding import compose, grounding_options, repoint
from tbd_variants import DEFAULTS

from .configuration_tbd_vla import GROUND, TBDVLAConfig
from .runtime import TBDPolicy, task_words


def dataset_tasks(meta):
    """The task strings of a LeRobotDatasetMetadata (v3: a DataFrame indexed by the task; v2: a
    dict from task index to task)."""
    tasks = meta.tasks
    if hasattr(tasks, "iloc"):
        tasks = tasks.index
    elif isinstance(tasks, dict):
        tasks = tasks.values()
    return [str(t) for t in tasks]


def fill_from_dataset(config, meta):
    """The vocabulary from the dataset's tasks, unless the config gives one, and, with
    grounding='auto', the grounding part as train.py turns it on for a file with the toy's labels
    (observation.ground.goal); written into the config, so a checkpoint carries them."""
    if not config.words:
        config.words = list(task_words(dataset_tasks(meta)))
    if config.grounding != "auto":
        return
    features = meta.features
    flags = grounding_options(GROUND + "goal" in features, GROUND + "agent" in features,
                              features["observation.state"]["shape"][0])
    for name, on in flags.items():
        setattr(config, name, on)
    colours = (features.get(GROUND + "xy") or {}).get("names") or {}
    config.ground_colours = list(colours.get("colours", [])) if isinstance(colours, dict) else []


class TBDVLAPolicy(PreTrainedPolicy):
    config_class = TBDVLAConfig
    name = "tbd_vla"

    def __init__(self, config, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if dataset_meta is not None:
            fill_from_dataset(config, dataset_meta)
        model, grounding = compose(*config.model_config())
        decode = {k: getattr(config, k) for k, v in DEFAULTS.items()
                  if getattr(config, k) != v}                            # the variants', when set
        self.runtime = TBDPolicy(model, grounding, latency=config.latency, rtc=config.rtc,
                                 freeze=config.freeze, seed=config.seed, image_fit=config.image_fit,
                                 **decode)
        if dataset_stats is not None:     # then a raw batch (no processor in front) is told apart
            self.runtime.set_stats(dataset_stats, normalized_by="MIN_MAX")
        else:                             # from_pretrained: the weights bring the [-1, 1] ranges
            model.set_stats(model.state_lo, model.state_hi, model.action_lo, model.action_hi)
            self.runtime.declared = "MIN_MAX"             # a new TBDVLA's ranges are [-1, 1]
        self.rng = np.random.default_rng(config.seed)        # re-pointing's draws

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """LeRobot's, after refusing by name the project's own checkpoints (train.py's ckpt.pt, a
        TBDPolicy.save_pretrained folder), which policy.TBDPolicy.from_pretrained reads."""
        path = str(pretrained_name_or_path)
        if os.path.isfile(path) or os.path.isfile(os.path.join(path, "model.pt")):
            raise ValueError(f"{path} is a checkpoint of this project's own format (train.py's, or "
                             "TBDPolicy.save_pretrained's), not a LeRobot one: load it with "
                             "policy.TBDPolicy.from_pretrained")
        return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)

    def get_optim_params(self):
        return self.runtime.get_optim_params(self.config.optimizer_weight_decay)

    def reset(self):
        self.runtime.reset()

    def forward(self, batch, reduction="mean"):
        """The masked block-diffusion loss of a preprocessed batch, and its parts for the log."""
        if self.training and self.config.repoint_frac > 0:
            batch = self.repointed(batch)
        loss, logs = self.runtime(batch, reduction)
        return loss, {k: v for k, v in logs.items() if not isinstance(v, list)}

    @torch.no_grad()
    def predict_action_chunk(self, batch, **kwargs):
        return self.runtime.predict_action_chunk(batch, **kwargs)

    @torch.no_grad()
    def select_action(self, batch, **kwargs):
        return self.runtime.select_action(batch, **kwargs)

    def repointed(self, batch):
        """train.py's re-pointing of recorded instructions (policy.repoint) on LeRobot's batch,
        when it has the colour labels: each scene of a dataset comes with one instruction, and
        without it a run may learn the scene's goal from the image instead of the word."""
        colours = list(self.config.ground_colours)
        if not colours or any(GROUND + k not in batch for k in ("goal", "xy", "present")):
            return batch
        N = len(batch["task"])
        view = {"task": list(batch["task"]), "ground.goal": batch[GROUND + "goal"].clone(),
                "ground.xy": batch[GROUND + "xy"].view(N, -1, 2),           # [N, 2C] -> [N, C, 2]
                "ground.present": batch[GROUND + "present"] > 0.5,
                "action_is_pad": batch["action_is_pad"].clone()}
        repoint(view, colours, self.rng, self.config.repoint_frac)
        return {**batch, "task": view["task"], GROUND + "goal": view["ground.goal"],
                "action_is_pad": view["action_is_pad"]}
