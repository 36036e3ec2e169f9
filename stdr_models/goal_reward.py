"""VIP and LIV as goal-conditioned rewards, behind the same online interface as STDR.

- VIP: R(o_{t-1}, o_t; g) = S(o_t; g) - S(o_{t-1}; g) with S(o; g) = -||φ(o) - φ(g)||, the change
  in negative embedding distance to the goal (VIP §4).
- LIV: R(o_t; g) = cos(φ(o_t), φ(g)), the similarity to the goal embedding (an image goal, or the
  task text through CLIP's text tower).
The goal image embedding is the mean embedding of the last `goal_frames` frames of the dataset's
expert demos. Optional TCL fine-tuning (time-contrastive, Sermanet et al. 2018) trains a linear
head on the frozen embeddings of our demos (InfoNCE: frames a few steps apart attract, frames far
apart in the same episode repel), as the paper does for its real-robot comparison.

A checkpoint folder holds config.json and model.safetensors (head + goal). The frozen encoder is
rebuilt from its official weights file (the path is stored), not copied.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stdr_models.goal_encoders import GOAL_METHODS, build_goal_encoder


@dataclass
class GoalRewardConfig:
    method: str  # vip | liv
    camera: str  # dataset camera (observation.images.<camera>)
    image_size: int  # camera resolution the env renders (the encoder resizes to 224 itself)
    weights: str | None = None  # official checkpoint file (None: the official package's default path)
    random_init: bool = False  # explicit opt-in to a randomly initialised encoder (tests)
    seed: int = 0
    goal: str = "image"  # image: mean embedding of the demos' last frames; text: the instruction (LIV)
    instruction: str | None = None
    goal_frames: int = 5
    head_dim: int | None = None  # TCL head output size (None: the raw embedding)
    dataset_fingerprint: str | None = None
    type: str = "goal-reward"

    def __post_init__(self) -> None:
        if self.method not in GOAL_METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(GOAL_METHODS)}")
        if self.goal not in ("image", "text"):
            raise ValueError(f"goal must be 'image' or 'text', got {self.goal!r}")
        if self.goal == "text" and (self.method != "liv" or not self.instruction):
            raise ValueError("a text goal needs method 'liv' and an instruction")


class GoalRewardModel(nn.Module):
    def __init__(self, config: GoalRewardConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = build_goal_encoder(config.method, weights=config.weights, random_init=config.random_init,
                                          seed=config.seed)
        dim = self.encoder.dim
        self.head = nn.Linear(dim, config.head_dim) if config.head_dim else nn.Identity()
        self.register_buffer("goal", torch.zeros(config.head_dim or dim))

    @property
    def device(self) -> torch.device:
        return self.goal.device

    @torch.no_grad()
    def embed_frozen(self, frames: np.ndarray | Tensor, batch_size: int = 32) -> Tensor:
        frames = torch.as_tensor(np.asarray(frames)) if not torch.is_tensor(frames) else frames
        return torch.cat([self.encoder(frames[i : i + batch_size]) for i in range(0, len(frames), batch_size)])

    def embed(self, frames) -> Tensor:
        with torch.no_grad():
            return self.head(self.embed_frozen(frames))

    def reward(self, emb: Tensor, prev: Tensor) -> Tensor:
        if self.config.method == "vip":
            return self.value(emb) - self.value(prev)
        return self.value(emb)

    def value(self, emb: Tensor) -> Tensor:
        """The per-frame score: VIP's S(o; g) = -||φ(o) - φ(g)||, LIV's cos(φ(o), φ(g))."""
        g = self.goal[None]
        if self.config.method == "vip":
            return -torch.linalg.norm(emb - g, dim=-1)
        return F.cosine_similarity(emb, g, dim=-1)

    def save_pretrained(self, path: str | Path) -> Path:
        from safetensors.torch import save_file

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.contiguous() for k, v in self.state_dict().items() if not k.startswith("encoder.")}
        save_file(state, path / "model.safetensors")
        (path / "config.json").write_text(json.dumps(dataclasses.asdict(self.config), indent=2) + "\n")
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu") -> GoalRewardModel:
        from safetensors.torch import load_file

        path = Path(path)
        cfg_path = path / "config.json"
        if not cfg_path.exists():
            raise FileNotFoundError(f"{path}: no goal-reward checkpoint (config.json) there; build one with "
                                    "`python -m recipes.train_goal_reward`")
        d = json.loads(cfg_path.read_text())
        if d.get("type") != "goal-reward":
            raise ValueError(f"{cfg_path}: type {d.get('type')!r} is not a VIP/LIV goal reward")
        model = cls(GoalRewardConfig(**d))
        missing, unexpected = model.load_state_dict(load_file(path / "model.safetensors"), strict=False)
        if unexpected or [k for k in missing if not k.startswith("encoder.")]:
            raise ValueError(f"{path}: checkpoint does not match its config (missing {missing}, unexpected "
                             f"{unexpected})")
        return model.to(device).eval()


def tcl_finetune(model: GoalRewardModel, episodes: list[Tensor], *, steps: int, batch_size: int = 64,
                 positive_window: int = 3, negative_gap: int = 15, negatives: int = 8, temperature: float = 0.1,
                 lr: float = 1e-3, seed: int = 0) -> list[float]:
    """Time-contrastive training of the head on frozen embeddings (one (T, D) tensor per demo)."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(model.head.parameters(), lr=lr)
    usable = [e for e in episodes if len(e) > negative_gap + 1]
    if not usable:
        raise ValueError(f"TCL needs demos longer than negative_gap + 1 = {negative_gap + 1} frames")
    losses = []
    model.head.train()
    for _ in range(steps):
        a, p, n = [], [], []
        for _ in range(batch_size):
            e = usable[rng.integers(len(usable))]
            t = int(rng.integers(len(e)))
            tp = int(np.clip(t + rng.integers(-positive_window, positive_window + 1), 0, len(e) - 1))
            far = np.concatenate([np.arange(0, max(t - negative_gap, 0)), np.arange(t + negative_gap + 1, len(e))])
            tn = rng.choice(far, negatives) if len(far) else rng.integers(len(e), size=negatives)
            a.append(e[t])
            p.append(e[tp])
            n.append(e[tn])
        za = F.normalize(model.head(torch.stack(a)), dim=-1)
        zp = F.normalize(model.head(torch.stack(p)), dim=-1)
        zn = F.normalize(model.head(torch.stack(n)), dim=-1)  # (B, negatives, D)
        logits = torch.cat([(za * zp).sum(-1, keepdim=True), torch.einsum("bd,bnd->bn", za, zn)], 1) / temperature
        loss = F.cross_entropy(logits, torch.zeros(len(za), dtype=torch.long))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.head.eval()
    return losses


class GoalReward:
    """Online VIP/LIV reward for N envs: frames (N, H, W, 3) uint8, success (N,) -> rewards (N,).
    Keeps each env's previous embedding (VIP's reward is a difference); 1.0 on success.

    Reward forms (stdr_models.reward_forms): `paper` is each method's own reward; `potential` shapes
    with Phi = the method's score (VIP: S(o; g), so r = success + gamma S(o') - S(o), VIP's own
    difference with the discount; LIV: the cosine); `capped` applies to LIV only (c * max(cos, 0)):
    VIP's score is unbounded."""

    def __init__(self, model: GoalRewardModel, num_envs: int = 1, *, form: str = "paper", gamma: float = 0.99,
                 cap: float | None = None) -> None:
        from stdr_models.reward_forms import DEFAULT_REWARD_CAP, RewardShaper

        if form == "capped" and model.config.method == "vip":
            raise ValueError("--reward-form capped does not apply to VIP (its score is unbounded): use paper or "
                             "potential")
        self.model = model.eval()
        self.config = model.config
        self.num_envs = num_envs
        self.device = model.device
        self._prev = torch.zeros(num_envs, model.goal.shape[0], device=self.device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self.shaper = RewardShaper(num_envs, form, gamma=gamma, cap=DEFAULT_REWARD_CAP if cap is None else cap,
                                   device=self.device)

    @classmethod
    def from_pretrained(cls, path: str | Path, *, device: str = "auto", num_envs: int = 1, **form) -> GoalReward:
        from stdr_models.online import resolve_device

        return cls(GoalRewardModel.from_pretrained(path, resolve_device(device)), num_envs, **form)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def reset(self, env_ids=None) -> None:
        from stdr_models.online import mark_fresh

        mark_fresh(self._fresh, env_ids)
        self.shaper.reset(env_ids)

    @torch.no_grad()
    def prime(self, env_ids, frames: np.ndarray) -> None:
        ids = torch.as_tensor(np.asarray(env_ids), dtype=torch.long, device=self.device)
        if len(ids):
            self._prev[ids] = self.model.embed(frames)
            self._fresh[ids] = False
            if self.shaper.form == "potential":
                self.shaper.reset(ids, self.model.value(self._prev[ids]))

    @torch.no_grad()
    def __call__(self, frames: np.ndarray, success: np.ndarray | None = None) -> np.ndarray:
        if frames.ndim != 4 or frames.shape[0] != self.num_envs or frames.dtype != np.uint8:
            raise ValueError(f"expected uint8 frames of shape ({self.num_envs}, H, W, 3), got {frames.dtype} "
                             f"{frames.shape}")
        emb = self.model.embed(frames)
        prev = torch.where(self._fresh[:, None], emb, self._prev)
        self._prev, self._fresh = emb, torch.zeros_like(self._fresh)
        s = None if success is None else torch.as_tensor(np.asarray(success), device=self.device).bool()
        if self.shaper.form == "paper":
            r = self.model.reward(emb, prev)
            if s is not None:
                r = torch.where(s, torch.ones_like(r), r)
        else:
            value = self.model.value(emb)
            r = self.shaper(value.clamp_min(0.0) if self.shaper.form == "capped" else value, s)
        return r.cpu().numpy().astype(np.float32)
