"""make_tbd_vla_pre_post_processors: LeRobot's normalizer in front of the policy (MIN_MAX for
state and action, images as they come), its unnormalizer behind it. The grounding labels
(observation.ground.*) are image coordinates in [-1, 1] already, so the normalizer leaves them."""
from lerobot.processor import (AddBatchDimensionProcessorStep, DeviceProcessorStep,
                               NormalizerProcessorStep, PolicyProcessorPipeline,
                               RenameObservationsProcessorStep, UnnormalizerProcessorStep)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_tbd_vla import GROUND


def make_tbd_vla_pre_post_processors(config, dataset_stats=None):
    features = {k: f for k, f in {**config.input_features, **config.output_features}.items()
                if not k.startswith(GROUND)}
    pre = [RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
           DeviceProcessorStep(device=config.device),
           NormalizerProcessorStep(features=features, norm_map=config.normalization_mapping,
                                   stats=dataset_stats, device=config.device)]
    post = [UnnormalizerProcessorStep(features=config.output_features,
                                      norm_map=config.normalization_mapping, stats=dataset_stats),
            DeviceProcessorStep(device="cpu")]
    return (PolicyProcessorPipeline(steps=pre, name=POLICY_PREPROCESSOR_DEFAULT_NAME),
            PolicyProcessorPipeline(steps=post, name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
                                    to_transition=policy_action_to_transition,
                                    to_output=transition_to_policy_action))
