"""TBDVLAConfig: `--policy.type=tbd_vla`, everything a reload needs in one config.json.

Its fields are LeRobot's (PreTrainedConfig), every field of tbd_vla.TBDConfig but the three that
the dataset's features give (D_s, D_a and the cameras), tbd_grounding.GroundingConfig's, the
decoding variants' (mode_window, temperature), the runtime's options (policy.py's
TBDPolicy) and the training recipe of train.py. The vocabulary (`words`, unless given) and the
grounding part (`grounding='auto'`) come from the dataset when the policy is first made and are
written back here, so a checkpoint reloads without the dataset.

Normalization has one owner: LeRobot's processors. They map state and action to [-1, 1] (MIN_MAX,
the only mode the tokenizer's N_b bins of [-1, 1] take exactly) and the model bins what arrives.
"""
from dataclasses import dataclass, field, fields, make_dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim.lr_scheduler import LambdaLR

from tbd_grounding import GroundingConfig, split_options
from tbd_variants import DEFAULTS
from tbd_vla import TBDConfig

from .runtime import IMAGE_FITS, warmup_stable_decay

FROM_FEATURES = ("D_s", "D_a", "cameras")      # TBDConfig fields the dataset's features set
GROUND = "observation.ground."                 # the toy's grounding labels, as LeRobot features
# what the tokenizer takes exactly: images in [0, 1] as they come, state and action in [-1, 1]
NORMALIZATION = {"VISUAL": (NormalizationMode.IDENTITY,), "STATE": (NormalizationMode.MIN_MAX,),
                 "ACTION": (NormalizationMode.MIN_MAX,)}


@LRSchedulerConfig.register_subclass("tbd_vla_wsd")
@dataclass
class WarmupStableDecayConfig(LRSchedulerConfig):
    """train.py's schedule: linear warmup, constant, then a cosine to min_lr over the last
    num_decay_steps of the run (0: all after the warmup)."""
    num_warmup_steps: int = 200
    num_decay_steps: int = 1000
    peak_lr: float = 2e-3
    min_lr: float = 1e-4

    def build(self, optimizer, num_training_steps):
        def factor(step):                # LambdaLR multiplies the optimizer's lr (= peak_lr)
            return warmup_stable_decay(step, num_training_steps, self.num_warmup_steps,
                                       self.num_decay_steps, self.peak_lr, self.min_lr) / self.peak_lr
        return LambdaLR(optimizer, factor)


def model_fields():
    """(name, type, field) of each TBDConfig and GroundingConfig field the config carries; tuples
    become lists."""
    out = []
    for f in fields(TBDConfig) + fields(GroundingConfig):
        if f.name in FROM_FEATURES:
            continue
        if isinstance(f.default, tuple):
            out.append((f.name, list[str], field(default_factory=lambda d=f.default: list(d))))
        else:
            out.append((f.name, type(f.default), field(default=f.default)))
    return out


# Every TBDConfig field but those the features give, with its default, in one step: the plugin
# follows tbd_vla.py's config without a second copy of it.
ModelFields = make_dataclass("ModelFields", model_fields())


@PreTrainedConfig.register_subclass("tbd_vla")
@dataclass
class TBDVLAConfig(PreTrainedConfig, ModelFields):
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {k: v[0] for k, v in NORMALIZATION.items()})
    # the runtime (policy.TBDPolicy): real-time chunking, the sampling seed, non-square images
    latency: int = 0
    rtc: str = "rtc"
    freeze: str = "executed"
    seed: int = 0
    image_fit: str = "pad"
    # tbd_variants.py's decoding options (decoding='mode' reads mode_window; temperature > 0 samples)
    mode_window: int = DEFAULTS["mode_window"]
    temperature: float = DEFAULTS["temperature"]
    # 'auto': the grounding part when the dataset has its labels (observation.ground.*); 'off'
    grounding: str = "auto"
    # train.py's share of instructions re-pointed at another target in the scene (policy.repoint)
    repoint_frac: float = 0.3
    # train.py's recipe (AdamW, betas 0.9 / 0.95, warmup, hold, cosine); lerobot-train --steps is its length
    optimizer_lr: float = 2e-3
    optimizer_weight_decay: float = 0.01
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 200
    scheduler_decay_steps: int = 1000
    scheduler_min_lr: float = 1e-4

    def __post_init__(self):
        super().__post_init__()
        for kind, ok in NORMALIZATION.items():
            mode = NormalizationMode(self.normalization_mapping.get(kind, ok[0]))
            if mode not in ok:
                raise ValueError(f"tbd_vla normalizes {kind} by {[m.value for m in ok]} only, not "
                                 f"{mode.value}: its tokenizer bins [-1, 1] exactly, which MIN_MAX "
                                 "gives state and action; images come in [0, 1] (IDENTITY)")
        if self.image_fit not in IMAGE_FITS:
            raise ValueError(f"image_fit={self.image_fit!r} is not one of {IMAGE_FITS}")
        if self.grounding not in ("auto", "off"):
            raise ValueError(f"grounding={self.grounding!r} is not one of ('auto', 'off')")
        self.model_config()                           # the configs' own checks, now

    def model_config(self):
        """(tbd_vla.TBDConfig, tbd_grounding.GroundingConfig) of this config and its features (a
        dataset's or a checkpoint's)."""
        d = {f.name: getattr(self, f.name) for f in fields(ModelFields)}
        state = (self.input_features or {}).get("observation.state")
        action = (self.output_features or {}).get("action")
        if state is not None and action is not None:
            d.update(D_s=int(state.shape[0]), D_a=int(action.shape[0]), cameras=self.cameras())
        return split_options(d)

    def cameras(self):
        """TBDConfig.cameras: () for one 'observation.image', else the observation.images.* names."""
        keys = [k for k, f in (self.input_features or {}).items() if f.type is FeatureType.VISUAL]
        if keys == ["observation.image"]:
            return ()
        return tuple(k.removeprefix("observation.images.") for k in keys)

    def validate_features(self):
        """One state, one action, RGB cameras named as LeRobot names them; the grounding labels
        (observation.ground.*) are optional."""
        inputs = self.input_features or {}
        outputs = self.output_features or {}
        if "observation.state" not in inputs or "action" not in outputs:
            raise ValueError(f"tbd_vla needs 'observation.state' and 'action' features; got inputs "
                             f"{sorted(inputs)}, outputs {sorted(outputs)}")
        visual = [k for k, f in inputs.items() if f.type is FeatureType.VISUAL]
        named = visual == ["observation.image"] or all(k.startswith("observation.images.")
                                                       for k in visual)
        if not visual or not named or any(inputs[k].shape[0] != 3 for k in visual):
            raise ValueError(f"tbd_vla reads RGB cameras [3, H, W] at 'observation.image' (one) or "
                             f"'observation.images.<name>'; got {[(k, inputs[k].shape) for k in visual]}")
        others = [k for k, f in inputs.items() if f.type is FeatureType.STATE
                  and k != "observation.state" and not k.startswith(GROUND)]
        if others:
            raise ValueError(f"tbd_vla reads 'observation.state' alone, not {others}")

    def get_optimizer_preset(self):
        return AdamWConfig(lr=self.optimizer_lr, betas=(0.9, 0.95),
                           weight_decay=self.optimizer_weight_decay,
                           grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self):
        return WarmupStableDecayConfig(num_warmup_steps=self.scheduler_warmup_steps,
                                       num_decay_steps=self.scheduler_decay_steps,
                                       peak_lr=self.optimizer_lr, min_lr=self.scheduler_min_lr)

    @property
    def observation_delta_indices(self):
        return None

    @property
    def action_delta_indices(self):
        return list(range(self.H_p))                 # the chunk [H_p, D_a] of each frame

    @property
    def reward_delta_indices(self):
        return None
