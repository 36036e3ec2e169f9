"""STDR reward model configuration, registered with LeRobot's reward-model registry as "stdr".

Everything the model needs to be rebuilt lives here and is saved as the checkpoint's config.json
(LeRobot's layout: config.json + model.safetensors): the encoder and image size, the window L,
the stages, the gates' thresholds (delta calibrated from data, kappa and eta constants), the loss
weights and the ablation switches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.rewards import RewardModelConfig

from stdr_models.encoders import ENCODERS


@RewardModelConfig.register_subclass("stdr")
@dataclass
class STDRConfig(RewardModelConfig):
    # --- inputs -----------------------------------------------------------------------------
    encoder: str = "efficientnet-lite0"  # frozen trunk (see stdr_models.encoders)
    encoder_pretrained: bool = True  # False only when asked for: random trunk weights
    camera: str = "corner"  # dataset camera the model looks at (observation.images.<camera>)
    image_size: int = 128  # frames are resized to image_size x image_size
    window: int = 16  # L: frames in the discriminator's / VAE's window (0.2 s at 80 fps)
    render_profile: str = "full"  # how the training frames were rendered (stdr_data.render); RL renders the same

    # --- stages -----------------------------------------------------------------------------
    stage_names: list[str] = field(default_factory=lambda: ["stage_1", "stage_2"])
    grasp_stage: int | None = None  # the stage the grasp gate guards (None: no gate)

    # --- architecture -----------------------------------------------------------------------
    feature_dim: int = 1280  # the encoder's output size (checked against the encoder)
    proj_dim: int = 128  # frame features are projected to this size for the LSTM / VAE
    lstm_hidden: int = 128
    vae_latent: int = 16
    vae_hidden: int = 256
    grasp_hidden: int = 128
    progress_hidden: int = 256
    stage_embedding_dim: int = 32

    # --- losses (paper §III-C): L = reg*L_reg + rank*L_rank + iso*L_iso + cons*L_cons -------
    lambda_reg: float = 1.0
    lambda_rank: float = 0.5
    lambda_iso: float = 0.5
    lambda_cons: float = 0.1
    rank_margin: float = 0.05
    rank_pairs: str = "segment"  # L_rank pairs i < j: from the whole stage segment, or "clip" (inside 8-frame clips)
    rewind_prob: float = 0.3  # share of progress clips played forward then partly backward
    vae_beta: float = 1e-3
    # hinge pushing negative windows' reconstruction error above this: an absolute error on standardised features
    vae_negative_margin: float = 2.0

    # --- gates and fusion (delta is set from data at training time; kappa and eta are constants) --
    delta: float = 1.0  # VAE reconstruction error above which the stage resets to 0 (calibrated by training)
    kappa: float = 1.0  # g = sigmoid(-kappa * d), a constant
    eta: float = 10.0  # Mahalanobis distance above which progress is 0, a constant
    neighbours: int = 5  # k of the nearest-neighbour progress fallback

    # --- ablations ----------------------------------------------------------------------------
    use_stage: bool = True  # False: progress-only (one global stage, no discriminator)
    use_progress: bool = True  # False: stage-only (p = 0)
    use_grasp_gate: bool = True
    use_ood_gates: bool = True  # VAE reset and Mahalanobis gating of progress

    # --- provenance ---------------------------------------------------------------------------
    dataset_fingerprint: str = ""
    label_source: str = ""  # the annotator whose labels trained the model

    # --- training (recipes.train_reward) -------------------------------------------------------
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    epochs: int = 30
    batch_size: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}")
        if self.render_profile not in ("full", "fast"):
            raise ValueError(f"render_profile must be 'full' or 'fast', got {self.render_profile!r}")
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if len(self.stage_names) < 1 or len(set(self.stage_names)) != len(self.stage_names):
            raise ValueError(f"stage_names must be non-empty and unique, got {self.stage_names}")
        if self.grasp_stage is not None and not 0 <= self.grasp_stage < self.num_stages - 1:
            raise ValueError(f"grasp_stage {self.grasp_stage} must be a stage with a successor "
                             f"(0..{self.num_stages - 2})")
        if not (self.use_stage or self.use_progress):
            raise ValueError("use_stage and use_progress cannot both be off: the reward would be constant")
        for name in ("lambda_reg", "lambda_rank", "lambda_iso", "lambda_cons", "kappa", "eta", "delta"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.rank_pairs not in ("segment", "clip"):
            raise ValueError(f"rank_pairs must be 'segment' or 'clip', got {self.rank_pairs!r}")
        if not 0 <= self.rewind_prob <= 1:
            raise ValueError(f"rewind_prob must be in [0, 1], got {self.rewind_prob}")
        if self.neighbours < 1:
            raise ValueError(f"neighbours must be >= 1, got {self.neighbours}")

    @property
    def num_stages(self) -> int:
        return len(self.stage_names)

    @property
    def gate_grasp(self) -> bool:
        return self.use_grasp_gate and self.grasp_stage is not None and self.use_stage

    @property
    def observation_delta_indices(self) -> list[int]:
        # LeRobot delivers the window as delta_timestamps: the last L frames, current one last.
        return list(range(1 - self.window, 1))

    def get_optimizer_preset(self):
        from lerobot.optim import AdamWConfig

        return AdamWConfig(lr=self.learning_rate, weight_decay=self.weight_decay)

    def validate_features(self) -> None:
        pass
