"""LeRobot pre/post-processing for the STDR reward model (`make_stdr_pre_post_processors`).

Pre: add the batch dimension, resize camera images to the model's input size (LeRobot's own
`ImageCropResizeProcessorStep`), move to the model's device. Post: back to the CPU. The encoder's
ImageNet normalisation happens inside the model, like the online API, so both paths see the same
input. (The online API downscales with OpenCV's area filter, this step with torchvision's
antialiased resize: identical only when no resize is needed.)
"""

from __future__ import annotations

from typing import Any

from lerobot.lerobot_types import PolicyAction
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyProcessorPipeline,
    policy_action_to_transition,
    transition_to_policy_action,
)
from lerobot.processor.hil_processor import ImageCropResizeProcessorStep
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from stdr_models.configuration_stdr import STDRConfig

Preprocessor = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]]
Postprocessor = PolicyProcessorPipeline[PolicyAction, PolicyAction]


def make_stdr_pre_post_processors(
    config: STDRConfig, dataset_stats: dict | None = None, dataset_meta: Any = None
) -> tuple[Preprocessor, Postprocessor]:
    size = (config.image_size, config.image_size)
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[AddBatchDimensionProcessorStep(), ImageCropResizeProcessorStep(resize_size=size),
               DeviceProcessorStep(device=config.device or "cpu")],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME,
    )
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[DeviceProcessorStep(device="cpu")],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
