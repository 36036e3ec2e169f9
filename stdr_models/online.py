"""The online STDR reward: the hot path of RL.

`STDRReward` scores N parallel environments per step. Each new frame is encoded once; a rolling
window of the last L features per environment feeds the stage discriminator, the VAE and the
fusion. After `reset(env_ids)` an environment's window is refilled with its next frame (as the
training windows are padded with an episode's first frame). Deterministic; batched; CPU here,
CUDA when present. The value (k + p)/K becomes the RL reward by a form (`stdr_models.reward_forms`:
paper, capped, potential), optionally after stage hysteresis (a higher stage is paid after m
consecutive predictions of it).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from stdr_models.modeling_stdr import STDROutput, STDRRewardModel, check_success
from stdr_models.reward_forms import DEFAULT_REWARD_CAP, RewardShaper, StageHysteresis


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def env_indices(env_ids, num_envs: int, device=None) -> torch.Tensor:
    """Environment ids (a list, array or tensor of integers in [0, num_envs)) as a long tensor;
    negative, fractional, boolean or out-of-range ids are errors (never wrapped or truncated)."""
    ids = env_ids.detach().cpu().numpy() if torch.is_tensor(env_ids) else np.asarray(env_ids)
    if ids.ndim != 1 or (ids.size and (ids.dtype == bool or not np.issubdtype(ids.dtype, np.integer))):
        raise ValueError(f"env_ids must be a 1-D sequence of integer environment indices, got {env_ids!r}")
    if ids.size and (ids.min() < 0 or ids.max() >= num_envs):
        raise ValueError(f"env_ids must be in [0, {num_envs}), got {ids.tolist()}")
    return torch.as_tensor(ids.astype(np.int64), device=device)


def mark_fresh(fresh: torch.Tensor, env_ids=None) -> None:
    """Flag envs (all when None) as starting a new episode: their next frame refills their state."""
    if env_ids is None:
        fresh[:] = True
    else:
        fresh[env_indices(env_ids, len(fresh), fresh.device)] = True


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """Frames at the model's input size (camera frames may be larger: INTER_AREA downscale)."""
    if frames.shape[1] == size and frames.shape[2] == size:
        return frames
    import cv2

    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


class STDRReward:
    """`encoder_runtime`: auto (ONNX Runtime on the CPU, torch on CUDA), torch or onnx (see
    stdr_models.encoders.frame_encoder; the trunk is built on first use). `form`, `gamma`, `cap`: the
    reward form (paper: (k + p)/K, 1.0 on success, the model's own reward); `hysteresis`: m consecutive
    predictions before a higher stage is paid (1: none)."""

    def __init__(self, model: STDRRewardModel, num_envs: int = 1, *, encoder_runtime: str = "auto",
                 form: str = "paper", gamma: float = 0.99, cap: float = DEFAULT_REWARD_CAP,
                 hysteresis: int = 1) -> None:
        from stdr_models.encoders import resolve_runtime

        self.model = model.eval()
        self.config = model.config
        self.num_envs = num_envs
        self.device = model.feat_mean.device
        self.encoder_runtime = resolve_runtime(encoder_runtime, str(self.device), self.config.encoder_pretrained)
        self._encoder = None
        self._window = torch.zeros(num_envs, self.config.window, self.config.feature_dim, device=self.device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self.shaper = RewardShaper(num_envs, form, gamma=gamma, cap=cap, device=self.device)
        self.hysteresis = StageHysteresis(num_envs, hysteresis, device=self.device)
        self.last: STDROutput | None = None
        self.last_value: torch.Tensor | None = None  # (k + p)/K of the paid stage, before the form

    @classmethod
    def from_pretrained(cls, path: str | Path, *, device: str = "auto", num_envs: int = 1,
                        **form) -> STDRReward:
        from stdr_models.modeling_stdr import load_config

        config = load_config(path)
        config.device = resolve_device(device)
        model = STDRRewardModel.from_pretrained(path, config=config)
        return cls(model.to(config.device), num_envs, **form)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def reset(self, env_ids=None) -> None:
        """Start new episodes in these environments (all when None)."""
        mark_fresh(self._fresh, env_ids)
        self.hysteresis.reset(env_ids)
        self.shaper.reset(env_ids)

    @torch.no_grad()
    def prime(self, env_ids, frames: np.ndarray) -> None:
        """Start new episodes in `env_ids` with their first (reset) frames (len(env_ids), H, W, 3)."""
        if len(env_ids) == 0:
            return
        self.prime_features(env_ids, self.encode(frames))

    @torch.no_grad()
    def prime_features(self, env_ids, feats) -> None:
        """`prime` for frames already encoded (by `encode`, here or in an env worker)."""
        ids = env_indices(env_ids, self.num_envs, self.device)
        if len(ids) == 0:
            return
        feats = torch.as_tensor(feats if torch.is_tensor(feats) else np.asarray(feats), dtype=torch.float32,
                                device=self.device)
        if feats.shape != (len(ids), self.config.feature_dim):
            raise ValueError(f"expected features of shape ({len(ids)}, {self.config.feature_dim}), got "
                             f"{tuple(feats.shape)}")
        self._window[ids] = feats[:, None].expand(-1, self.config.window, -1)
        self._fresh[ids] = False
        self.hysteresis.reset(ids)
        if self.shaper.form == "potential":  # Phi(s_0): the reset frame's value, as the hysteresis would pay it
            out = self.model.score(self._window[ids])
            stage = out.stage if self.hysteresis.m == 1 else torch.zeros_like(out.stage)
            self.shaper.reset(ids, self._value(stage, torch.where(stage == out.stage, out.progress,
                                                                  torch.zeros_like(out.progress))))

    @property
    def render_profile(self) -> str:
        """The render profile the model was trained on (stdr_data.render): the env must render the same."""
        return getattr(self.config, "render_profile", "full")

    def encoder(self):
        if self._encoder is None:
            if self.encoder_runtime == "onnx":
                from stdr_models.encoders import OnnxEncoder

                self._encoder = OnnxEncoder(self.config.encoder, image_size=self.image_size,
                                            threads=torch.get_num_threads())
            else:
                self._encoder = self.model.encoder()
        return self._encoder

    @torch.no_grad()
    def encode(self, frames: np.ndarray) -> torch.Tensor:
        """Camera frames (N, H, W, 3) uint8 -> the frozen trunk's features (N, D), one call per batch."""
        feats = self.encoder()(torch.from_numpy(np.ascontiguousarray(self.resize_frames(frames))))
        return torch.from_numpy(feats).to(self.device) if isinstance(feats, np.ndarray) else feats

    def resize_frames(self, frames: np.ndarray) -> np.ndarray:
        return resize_frames(frames, self.image_size)

    @torch.no_grad()
    def __call__(self, frames: np.ndarray, success: np.ndarray | None = None) -> np.ndarray:
        """frames (N, H, W, 3) uint8, success (N,) -> rewards (N,) float32 in [0, 1]."""
        return self.score_features(self.encode(self.check_frames(frames)), success)

    def check_frames(self, frames: np.ndarray) -> np.ndarray:
        if torch.is_tensor(frames):
            frames = frames.detach().cpu().numpy()
        if not isinstance(frames, np.ndarray):
            raise ValueError(f"expected frames as a uint8 array (N, H, W, 3), got {type(frames).__name__}")
        if frames.ndim != 4 or frames.shape[0] != self.num_envs or frames.shape[-1] != 3:
            raise ValueError(f"expected frames of shape ({self.num_envs}, H, W, 3), got {frames.shape}")
        if frames.dtype != np.uint8:
            raise ValueError(f"expected uint8 frames, got {frames.dtype}")
        return frames

    @torch.no_grad()
    def score_features(self, feats, success: np.ndarray | None = None) -> np.ndarray:
        """The same step for frames already encoded: feats (N, D) -> rewards (N,)."""
        feats = torch.as_tensor(np.asarray(feats) if not torch.is_tensor(feats) else feats, dtype=torch.float32,
                                device=self.device)
        if feats.shape != (self.num_envs, self.config.feature_dim):
            raise ValueError(f"expected features of shape ({self.num_envs}, {self.config.feature_dim}), "
                             f"got {tuple(feats.shape)}")
        s = None if success is None else check_success(success, self.num_envs)  # bad input leaves the window as it is
        w = torch.roll(self._window, shifts=-1, dims=1)
        w[:, -1] = feats
        fresh = self._fresh
        w[fresh] = feats[fresh][:, None].expand(-1, self.config.window, -1)
        self._window = w
        self._fresh = torch.zeros_like(fresh)
        out = self.model.score(w, s)
        stage, progress = self.hysteresis(out.stage, out.progress)
        self.last_value = self._value(stage, progress)
        reward = self.shaper(self.last_value, s)
        self.last = dataclasses.replace(out, reward=reward, stage=stage, progress=progress)
        return reward.cpu().numpy().astype(np.float32)

    def _value(self, stage: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        """(k + p)/K in [0, 1], as STDRRewardModel.score computes it (without the success override)."""
        value = ((stage.float() + progress) / float(self.model.k_eff)).clamp(0.0, 1.0)
        return torch.nan_to_num(value, nan=0.0, posinf=1.0, neginf=0.0)
