"""The STDR reward model (paper §III-C/D) as a LeRobot `PreTrainedRewardModel`.

Parts, all on frozen per-frame encoder features (each frame is encoded once):
- stage discriminator: LSTM over the last L frame features -> K logits;
- VAE OOD gate over the same window: reconstruction error above delta resets the stage to 0;
- grasp gate: MLP on the current frame -> P(stable grasp); the stage may not pass the grasp stage
  without it;
- progress estimator: trainable layers FiLM-modulated by a learned stage embedding e_k, a fusion
  MLP, sigmoid -> p_reg in [0, 1];
- fusion: per-stage database of window-averaged fused features h with their progress; the
  Mahalanobis distance d of the current h to the stage's expert features gives
  g = sigmoid(-kappa d), p = g p_reg + (1 - g) p_near, and p = 0 when d > eta.
Reward: 1.0 on success, else k/K + p/K, always finite and in [0, 1].

The frozen encoder is not part of the state dict (it is rebuilt from `config.encoder`), so
model.safetensors holds the trained parts, the feature normalisation and the retrieval database.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.rewards.pretrained import PreTrainedRewardModel
from torch import Tensor, nn

from stdr_models.configuration_stdr import STDRConfig


@dataclass
class STDROutput:
    """Per-sample outputs of one scoring pass (all tensors of shape (B,) unless noted)."""

    reward: Tensor
    stage: Tensor  # after the gates
    raw_stage: Tensor  # the discriminator's argmax
    progress: Tensor  # fused progress in [0, 1]
    progress_reg: Tensor
    vae_error: Tensor
    grasp_prob: Tensor
    distance: Tensor  # normalised Mahalanobis distance to the stage's expert features


class NotAnSTDRCheckpoint(ValueError):
    """A path given as a checkpoint that is not one (a user error: one line, not a draccus or safetensors trace)."""

    def __init__(self, path, why: str) -> None:
        super().__init__(f"{path} is not an STDR checkpoint: {why}")


def load_config(path) -> STDRConfig:
    """The checkpoint's config.json (LeRobot's registry resolves its "type"); not STDR's is an error."""
    import json
    from pathlib import Path

    from lerobot.configs.rewards import RewardModelConfig

    file = Path(str(path)) / "config.json"
    if not file.is_file():
        raise NotAnSTDRCheckpoint(path, "no config.json (train one with `python -m recipes.train_reward`)")
    try:
        kind = json.loads(file.read_text()).get("type")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as e:
        raise NotAnSTDRCheckpoint(path, f"config.json is not a JSON object ({e})") from None
    if kind != STDRConfig.__name__.removesuffix("Config").lower():
        raise NotAnSTDRCheckpoint(path, f"config.json has \"type\": {kind!r}, expected \"stdr\"")
    try:
        config = RewardModelConfig.from_pretrained(path)
    except Exception as e:  # draccus: fields of another version or hand-edited values
        raise NotAnSTDRCheckpoint(path, f"config.json does not parse as an STDR config ({str(e).splitlines()[0]})") \
            from e
    if not isinstance(config, STDRConfig):
        raise NotAnSTDRCheckpoint(path, f"it holds a {type(config).__name__} checkpoint")
    return config


def check_success(success, n: int) -> Tensor:
    """`success` as a (n,) bool tensor: one flag per window, bools or exact 0/1 numbers (a tensor, an
    array or a list). Anything else (another shape, NaN, 0.5) is an error, never broadcast or rounded:
    success pays the maximum reward."""
    import numpy as np

    if not torch.is_tensor(success):
        success = np.asarray(success)
        if success.dtype.kind not in "biuf":
            raise ValueError(f"success must be bool (or 0/1 numbers), got dtype {success.dtype}")
    t = success if torch.is_tensor(success) else torch.as_tensor(success)
    if tuple(t.shape) != (n,):
        raise ValueError(f"success must have shape ({n},), one flag per environment/window, got {tuple(t.shape)}")
    if t.dtype == torch.bool:
        return t
    if t.is_complex() or not (t.is_floating_point() or t.dtype in (torch.uint8, torch.int8, torch.int16,
                                                                   torch.int32, torch.int64)):
        raise ValueError(f"success must be bool (or 0/1 numbers), got dtype {t.dtype}")
    if not bool(((t == 0) | (t == 1)).all()):
        raise ValueError(f"success must be bool or exactly 0/1, got {t.tolist()[:8]} (NaN and fractions are errors)")
    return t == 1


class StageDiscriminator(nn.Module):
    def __init__(self, feature_dim: int, proj_dim: int, hidden: int, num_stages: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(feature_dim, proj_dim), nn.LayerNorm(proj_dim), nn.ReLU())
        self.lstm = nn.LSTM(proj_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, num_stages)

    def forward(self, window: Tensor) -> Tensor:  # (B, L, D) -> (B, K)
        out, _ = self.lstm(self.proj(window))
        return self.head(out[:, -1])


class WindowVAE(nn.Module):
    """VAE over a window of channel-pooled, standardised frame features (a fixed target: no collapse)."""

    def __init__(self, window: int, pooled_dim: int, hidden: int, latent: int) -> None:
        super().__init__()
        n = window * pooled_dim
        self.enc = nn.Sequential(nn.Linear(n, hidden), nn.ReLU(), nn.Linear(hidden, 2 * latent))
        self.dec = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(), nn.Linear(hidden, n))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # x (B, L*P)
        mu, logvar = self.enc(x).chunk(2, dim=-1)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
        return self.dec(z), mu, logvar


class FiLMProgress(nn.Module):
    """Phi(o_t, e_k): two FiLM-modulated layers on the frozen features, then a fusion MLP."""

    def __init__(self, feature_dim: int, hidden: int, num_stages: int, emb_dim: int) -> None:
        super().__init__()
        self.embedding = nn.Embedding(num_stages, emb_dim)
        self.l1, self.l2 = nn.Linear(feature_dim, hidden), nn.Linear(hidden, hidden)
        self.film1, self.film2 = nn.Linear(emb_dim, 2 * hidden), nn.Linear(emb_dim, 2 * hidden)
        self.fusion = nn.Sequential(nn.Linear(hidden, hidden // 2), nn.ReLU(), nn.Linear(hidden // 2, 1))

    @staticmethod
    def _film(x: Tensor, film: nn.Linear, e: Tensor) -> Tensor:
        gamma, beta = film(e).chunk(2, dim=-1)
        return F.relu((1 + gamma) * x + beta)

    def fused(self, feats: Tensor, stage: Tensor) -> Tensor:  # (..., D), (...) -> (..., H)
        e = self.embedding(stage)
        return self._film(self.l2(self._film(self.l1(feats), self.film1, e)), self.film2, e)

    def forward(self, feats: Tensor, stage: Tensor) -> tuple[Tensor, Tensor]:
        h = self.fused(feats, stage)
        return torch.sigmoid(self.fusion(h)).squeeze(-1), h


class STDRRewardModel(PreTrainedRewardModel):
    config_class = STDRConfig
    name = "stdr"

    def __init__(self, config: STDRConfig, database_size: int = 0, **kwargs) -> None:
        super().__init__(config)
        cfg = config
        self.k_eff = cfg.num_stages if cfg.use_stage else 1
        d, p = cfg.feature_dim, cfg.proj_dim
        if d % p:
            raise ValueError(f"feature_dim {d} must be a multiple of proj_dim {p} (channel pooling for the VAE)")
        self.discriminator = StageDiscriminator(d, p, cfg.lstm_hidden, cfg.num_stages)
        self.vae = WindowVAE(cfg.window, p, cfg.vae_hidden, cfg.vae_latent)
        self.grasp = nn.Sequential(nn.Linear(d, cfg.grasp_hidden), nn.ReLU(), nn.Linear(cfg.grasp_hidden, 1))
        self.progress = FiLMProgress(d, cfg.progress_hidden, self.k_eff, cfg.stage_embedding_dim)
        h = cfg.progress_hidden
        # Feature standardisation (from expert training frames) and the fusion statistics.
        self.register_buffer("feat_mean", torch.zeros(d))
        self.register_buffer("feat_std", torch.ones(d))
        self.register_buffer("stage_mean", torch.zeros(self.k_eff, h))
        self.register_buffer("stage_precision", torch.eye(h).repeat(self.k_eff, 1, 1))
        self.register_buffer("db_h", torch.zeros(database_size, h))
        self.register_buffer("db_progress", torch.zeros(database_size))
        self.register_buffer("db_stage", torch.zeros(database_size, dtype=torch.long))
        self._encoder = None  # frozen trunk, outside the state dict: see encoder()

    # -- loading -------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: STDRConfig | None = None, **kwargs):
        """LeRobot's loader, sized for the stored retrieval database; mismatches are errors."""
        from pathlib import Path

        from safetensors import safe_open

        path = Path(str(pretrained_name_or_path))
        if config is None:
            config = load_config(pretrained_name_or_path)
        weights = path / "model.safetensors"
        if not weights.is_file():
            raise NotAnSTDRCheckpoint(path, "no model.safetensors")
        try:
            with safe_open(str(weights), framework="pt") as f:
                size = f.get_slice("db_progress").get_shape()[0]
        except Exception as e:  # truncated or not safetensors at all
            raise NotAnSTDRCheckpoint(path, f"model.safetensors is unreadable ({e})") from None
        try:
            return super().from_pretrained(pretrained_name_or_path, config=config, strict=True, database_size=size,
                                           **kwargs)
        except RuntimeError as e:  # shape mismatches: another K, encoder or architecture
            raise ValueError(f"{path}: the checkpoint does not fit this configuration ({e})") from e

    def encoder(self):
        """The frozen image trunk named by the config (built on first use, on the model's device)."""
        from stdr_models.encoders import FrozenEncoder

        if self._encoder is None:
            enc = FrozenEncoder(self.config.encoder, pretrained=self.config.encoder_pretrained,
                                device=str(self.feat_mean.device))
            if enc.spec.dim != self.config.feature_dim:
                raise ValueError(f"encoder {enc.spec.name} gives {enc.spec.dim}-d features but the model was built "
                                 f"for {self.config.feature_dim}")
            object.__setattr__(self, "_encoder", enc)
        return self._encoder

    # -- pieces --------------------------------------------------------------------------------
    def normalise(self, feats: Tensor) -> Tensor:
        return (feats - self.feat_mean) / self.feat_std

    def vae_input(self, window_n: Tensor) -> Tensor:  # (B, L, D) normalised -> (B, L*P)
        b, length, d = window_n.shape
        return window_n.view(b, length, self.config.proj_dim, d // self.config.proj_dim).mean(-1).flatten(1)

    def vae_loss(self, window_n: Tensor, negatives_n: Tensor | None = None) -> Tensor:
        """Reconstruction + beta*KL on expert windows; a hinge pushes negative windows' error above
        the margin (normalised windows)."""
        cfg = self.config
        x = self.vae_input(window_n)
        recon, mu, logvar = self.vae(x)
        kl = -0.5 * torch.mean(1 + logvar - mu**2 - logvar.exp())
        loss = F.mse_loss(recon, x) + cfg.vae_beta * kl
        if negatives_n is not None:
            n = self.vae_input(negatives_n)
            nrec, _, _ = self.vae(n)
            loss = loss + F.relu(cfg.vae_negative_margin - ((nrec - n) ** 2).mean(-1)).mean()
        return loss

    def vae_error(self, window_n: Tensor) -> Tensor:
        x = self.vae_input(window_n)
        recon, _, _ = self.vae(x)
        return ((recon - x) ** 2).mean(-1)

    def distance(self, h: Tensor, stage: Tensor) -> Tensor:
        """Normalised Mahalanobis distance sqrt(diff' P diff / dim) to the stage's expert mean."""
        diff = h - self.stage_mean[stage]
        m = torch.einsum("bi,bij,bj->b", diff, self.stage_precision[stage], diff)
        return torch.sqrt(m.clamp_min(0) / h.shape[-1])

    def nearest_progress(self, h: Tensor, stage: Tensor) -> Tensor:
        if self.db_h.shape[0] == 0:
            return torch.zeros(h.shape[0], device=h.device)
        dist = torch.cdist(h, self.db_h)
        dist = dist.masked_fill(self.db_stage[None, :] != stage[:, None], float("inf"))
        k = min(self.config.neighbours, self.db_h.shape[0])
        vals, idx = dist.topk(k, largest=False)
        prog = self.db_progress[idx]
        valid = torch.isfinite(vals)
        return (prog * valid).sum(-1) / valid.sum(-1).clamp_min(1)

    # -- scoring -------------------------------------------------------------------------------
    @torch.no_grad()
    def score(self, window: Tensor, success: Tensor | None = None) -> STDROutput:
        """Score windows of raw frame features (B, L, D), current frame last."""
        cfg = self.config
        wn = self.normalise(window)
        cur = wn[:, -1]
        b = window.shape[0]
        zeros = torch.zeros(b, device=window.device)
        raw = self.discriminator(wn).argmax(-1) if cfg.use_stage else torch.zeros(b, dtype=torch.long,
                                                                                device=window.device)
        stage = raw.clone()
        err = self.vae_error(wn)
        if cfg.use_ood_gates:
            stage = torch.where(err > cfg.delta, torch.zeros_like(stage), stage)
        grasp = torch.sigmoid(self.grasp(cur)).squeeze(-1)
        if cfg.gate_grasp:
            blocked = (stage > cfg.grasp_stage) & (grasp < 0.5)
            stage = torch.where(blocked, torch.full_like(stage, cfg.grasp_stage), stage)
        if cfg.use_progress:
            fused = self.progress.fused(wn, stage[:, None].expand(-1, wn.shape[1]))  # every frame of the window
            p_reg = torch.sigmoid(self.progress.fusion(fused[:, -1])).squeeze(-1)  # = progress(cur, stage)
            h = fused.mean(1)
            d = self.distance(h, stage)
            if cfg.use_ood_gates:
                g = torch.sigmoid(-cfg.kappa * d)
                p = g * p_reg + (1 - g) * self.nearest_progress(h, stage)
                p = torch.where(d > cfg.eta, zeros, p)
            else:
                p = p_reg
        else:
            p_reg = p = d = zeros
        k = float(self.k_eff)
        reward = ((stage.float() + p) / k).clamp(0.0, 1.0)
        reward = torch.nan_to_num(reward, nan=0.0, posinf=1.0, neginf=0.0)
        if success is not None:
            reward = torch.where(check_success(success, b).to(reward.device), torch.ones_like(reward), reward)
        return STDROutput(reward, stage, raw, p, p_reg, err, grasp, d)

    # -- LeRobot API ---------------------------------------------------------------------------
    def _batch_window(self, batch: dict[str, Tensor]) -> Tensor:
        """Frames of the batch's window (B, L, C, H, W) or (B, C, H, W) floats in [0, 1] -> features."""
        key = f"observation.images.{self.config.camera}"
        if key not in batch:
            raise KeyError(f"batch has no {key!r} (the camera this model was trained on)")
        x = batch[key]
        if x.ndim == 4:
            x = x[:, None].expand(-1, self.config.window, -1, -1, -1)
        b, length = x.shape[:2]
        if length != self.config.window:
            raise ValueError(f"expected a window of {self.config.window} frames, got {length}")
        frames = (x.flatten(0, 1).permute(0, 2, 3, 1).clamp(0, 1) * 255).round().to(torch.uint8)
        if frames.shape[1] != self.config.image_size or frames.shape[2] != self.config.image_size:
            raise ValueError(f"frames are {tuple(frames.shape[1:3])}, the model expects "
                             f"{self.config.image_size}x{self.config.image_size} (use make_stdr_pre_post_processors)")
        return self.encoder()(frames).view(b, length, -1)

    def compute_reward(self, batch: dict[str, Tensor]) -> Tensor:
        success = batch.get("next.success")
        if success is not None:
            success = success.reshape(-1)
        return self.score(self._batch_window(batch), success).reward

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss on a LeRobot batch (window of frames + `stage_index`, `grasp` labels): the
        discriminator's cross-entropy, the VAE's reconstruction + KL on the batch's windows (LeRobot
        batches are taken as expert demos; the negatives' hinge needs our random rollouts) and the
        grasp gate's BCE. The progress losses need whole trajectories (ranking, isotonic, rewound
        clips) and are trained by recipes.train_reward, which also calibrates δ and the database."""
        feats = self._batch_window(batch)
        wn = self.normalise(feats)
        y = batch["stage_index"].reshape(-1).long()
        ce = F.cross_entropy(self.discriminator(wn), y)
        vae = self.vae_loss(wn)
        loss = ce + vae
        logs = {"stage_ce": ce.item(), "vae": vae.item()}
        if "grasp" in batch:
            logits = self.grasp(wn[:, -1]).squeeze(-1)
            g = F.binary_cross_entropy_with_logits(logits, batch["grasp"].reshape(-1).float())
            loss = loss + g
            logs["grasp_bce"] = g.item()
        return loss, logs
