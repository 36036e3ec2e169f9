"""How a learned reward's per-frame value becomes the RL reward (`--reward-form`), and online stage
hysteresis (`--stage-hysteresis`).

The value v in [0, 1] is STDR's (k + p)/K (the gated stage k of K, the progress p inside it), or a
goal reward's score. Success is the env's flag. Three forms:

- `paper`: r = 1 on success else v. The largest non-success value (last stage, p = 1) equals the
  success reward, so under absorbing success (1/(1-gamma) on the terminal step) and bootstrapping at
  truncation a policy hovering just short of success is worth as much as one that finishes, and more
  than one that finishes late: any classifier error near the end of the task is an attractor.
- `capped`: r = 1 on success else c * v with c < 1 (`--reward-cap`). Hovering forever is worth
  c/(1-gamma), finishing at step t at least gamma^t/(1-gamma): success dominates hovering for every
  finish earlier than log(c)/log(gamma) steps (c = 0.5, gamma = 0.99: 68 steps), not beyond.
- `potential`: potential-based shaping (Ng, Harada & Russell 1999) with Phi = v:
  r = success + gamma * Phi(s') - Phi(s). The shaping terms telescope, so the return of any episode is
  its sparse return minus Phi(s_0) (a constant of the start state): the optimal policy is the sparse
  reward's, hovering earns -(1-gamma) Phi per step and oscillating between stages earns nothing.

Episode boundaries, for `potential` (the choices that keep the telescoping exact):
- success ends the episode in an absorbing state whose potential is 0 (Grzes 2017, "Reward shaping in
  episodic RL"): the success step pays 1 - Phi(s); `AbsorbingSuccess` then adds 1/(1-gamma) - 1, so it
  pays 1/(1-gamma) - Phi(s).
- truncation at the horizon is not terminal: the frame at truncation keeps its real potential and
  SB3 bootstraps gamma V(s_T) on top (PPO's TimeLimit handling), as if the episode went on.
- a reset starts a new chain: Phi(s_0) is the value of the reset frame (the online rewards score it
  when the frame is primed); an env reset without a primed frame takes its first scored frame's
  potential as Phi(s_0), so that step pays (gamma - 1) Phi.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

REWARD_FORMS = ("paper", "capped", "potential")
DEFAULT_REWARD_FORM = "potential"
DEFAULT_REWARD_CAP = 0.5


def check_reward_form(form: str, cap: float = DEFAULT_REWARD_CAP, hysteresis: int = 1) -> str:
    if form not in REWARD_FORMS:
        raise ValueError(f"unknown --reward-form {form!r}; choose one of {', '.join(REWARD_FORMS)}")
    if not 0.0 < cap < 1.0:
        raise ValueError(f"--reward-cap must be in (0, 1) so that success dominates, got {cap}")
    if hysteresis < 1:
        raise ValueError(f"--stage-hysteresis must be >= 1 (1: no hysteresis), got {hysteresis}")
    return form


def form_reward(form: str, value: Tensor, success: Tensor, prev_potential: Tensor, *, gamma: float,
                cap: float = DEFAULT_REWARD_CAP) -> tuple[Tensor, Tensor]:
    """One step of a form: value v(s') (B,), success (B,) bool, Phi(s) (B,) -> (reward, Phi(s')).
    Phi(s') is 0 after a success (absorbing terminal state), else v(s') (used by `potential` only)."""
    success = success.bool()
    potential = torch.where(success, torch.zeros_like(value), value)
    if form == "paper":
        reward = torch.where(success, torch.ones_like(value), value)
    elif form == "capped":
        reward = torch.where(success, torch.ones_like(value), cap * value)
    elif form == "potential":
        reward = success.to(value.dtype) + gamma * potential - prev_potential
    else:
        raise ValueError(f"unknown reward form {form!r}; choose one of {', '.join(REWARD_FORMS)}")
    return reward, potential


class RewardShaper:
    """Per-env state of a reward form: the previous step's potential Phi(s) for N envs."""

    def __init__(self, num_envs: int, form: str = "paper", *, gamma: float = 0.99, cap: float = DEFAULT_REWARD_CAP,
                 device: str | torch.device = "cpu") -> None:
        check_reward_form(form, cap)
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.form, self.gamma, self.cap = form, gamma, cap
        self.potential = torch.zeros(num_envs, device=device)
        self.known = torch.zeros(num_envs, dtype=torch.bool, device=device)  # Phi(s) set since the reset

    def reset(self, env_ids=None, values: Tensor | None = None) -> None:
        """New episodes in `env_ids` (all when None); `values`: their reset frames' values, Phi(s_0)."""
        ids = slice(None) if env_ids is None else torch.as_tensor(np.asarray(env_ids), dtype=torch.long,
                                                                   device=self.potential.device)
        if values is None:
            self.known[ids] = False
        else:
            self.potential[ids] = values.to(self.potential)
            self.known[ids] = True

    def __call__(self, value: Tensor, success: Tensor | None = None) -> Tensor:
        value = value.to(self.potential)
        success = torch.zeros_like(value, dtype=torch.bool) if success is None else success.to(value.device).bool()
        prev = torch.where(self.known, self.potential, value)
        reward, self.potential = form_reward(self.form, value, success, prev, gamma=self.gamma, cap=self.cap)
        self.known = torch.ones_like(self.known)
        return reward


class StageHysteresis:
    """The stage that is paid, per env: a stage above the paid one is paid only after it has been
    predicted for `m` consecutive steps (then the lowest stage of those m steps is paid); a stage below
    is paid at once. While a higher stage is pending, the paid stage's last progress is kept. m = 1 is
    no hysteresis (the prediction is paid as it is)."""

    def __init__(self, num_envs: int, m: int = 1, device: str | torch.device = "cpu") -> None:
        if m < 1:
            raise ValueError(f"--stage-hysteresis must be >= 1 (1: no hysteresis), got {m}")
        self.m = m
        self.stage = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.progress = torch.zeros(num_envs, device=device)
        self.count = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.low = torch.zeros(num_envs, dtype=torch.long, device=device)  # lowest stage of the pending run

    def reset(self, env_ids=None) -> None:
        """New episodes start at stage 0 with nothing pending."""
        ids = slice(None) if env_ids is None else torch.as_tensor(np.asarray(env_ids), dtype=torch.long,
                                                                   device=self.stage.device)
        self.stage[ids] = 0
        self.progress[ids] = 0.0
        self.count[ids] = 0
        self.low[ids] = 0

    def __call__(self, stage: Tensor, progress: Tensor) -> tuple[Tensor, Tensor]:
        """Predicted (gated) stage and its progress (B,) -> the paid stage and progress (B,)."""
        stage = stage.to(self.stage)
        progress = progress.to(self.progress)
        if self.m == 1:
            self.stage, self.progress = stage.clone(), progress.clone()
            return stage, progress
        up = stage > self.stage
        self.low = torch.where(up & (self.count > 0), torch.minimum(self.low, stage), stage)
        self.count = torch.where(up, self.count + 1, torch.zeros_like(self.count))
        promote = up & (self.count >= self.m)
        hold = up & ~promote
        new_stage = torch.where(promote, self.low, torch.where(hold, self.stage, stage))
        # progress: the prediction's when its stage is paid as predicted, the paid stage's last while pending,
        # 0 when promoted to a lower stage than predicted (its progress was measured for another stage)
        new_progress = torch.where(hold, self.progress, torch.where(new_stage == stage, progress,
                                                                    torch.zeros_like(progress)))
        self.count = torch.where(promote, torch.zeros_like(self.count), self.count)
        self.stage, self.progress = new_stage, new_progress
        return new_stage, new_progress


def flip_rate(stages: np.ndarray) -> float:
    """Stage changes per frame of one episode's stage sequence (0 for fewer than 2 frames)."""
    s = np.asarray(stages)
    return float(np.mean(s[1:] != s[:-1])) if len(s) > 1 else 0.0


def stage_flips(stages: np.ndarray) -> int:
    """Number of stage changes in one episode's stage sequence."""
    s = np.asarray(stages)
    return int(np.sum(s[1:] != s[:-1])) if len(s) > 1 else 0


def hysteresis_stages(stages: np.ndarray, m: int) -> np.ndarray:
    """An offline stage sequence (T,) as the online hysteresis would pay it (progress ignored)."""
    h = StageHysteresis(1, m)
    s = torch.as_tensor(np.asarray(stages), dtype=torch.long)
    return np.array([int(h(s[t : t + 1], torch.zeros(1))[0][0]) for t in range(len(s))], dtype=np.int64)


def flip_summary(stage_seqs: list[np.ndarray], ms: tuple[int, ...] = (1, 3)) -> dict:
    """Stage flips of a set of episodes (one stage sequence each), as paid with hysteresis m for each m:
    mean flips per episode and mean flips per frame. m = 1 is the model's own (gated) stage."""
    out = {}
    for m in ms:
        paid = [hysteresis_stages(s, m) for s in stage_seqs]
        out[f"m{m}"] = {"flips_per_episode": float(np.mean([stage_flips(s) for s in paid])) if paid else None,
                        "flips_per_frame": float(np.mean([flip_rate(s) for s in paid])) if paid else None}
    return out
