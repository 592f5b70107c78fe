"""TBD-VLA as a LeRobot policy: `pip install -e lerobot_plugin`, then `lerobot-train --policy.type=tbd_vla`.
LeRobot imports every installed distribution named lerobot_policy_*; importing this registers the config."""
from .configuration_tbd_vla import TBDVLAConfig, WarmupStableDecayConfig
from .modeling_tbd_vla import TBDVLAPolicy
from .processor_tbd_vla import make_tbd_vla_pre_post_processors

__all__ = ["TBDVLAConfig", "TBDVLAPolicy", "WarmupStableDecayConfig", "make_tbd_vla_pre_post_processors"]
