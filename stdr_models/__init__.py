"""stdr_models: the STDR reward model (LeRobot reward-model plugin "stdr"), encoders, training, online API.

Importing the package registers `STDRConfig` as "stdr" with LeRobot's reward-model registry, so
`lerobot.rewards.factory.make_reward_model_config("stdr", ...)` and `make_reward_model(cfg)` find it.
"""

from stdr_models.configuration_stdr import STDRConfig

__all__ = ["STDRConfig"]
