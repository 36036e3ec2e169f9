"""An episode recorded from a simulator, before it is written to a dataset."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stdr_data import contract as C


@dataclass
class Episode:
    """Frame t holds observation o_t, the action a_t taken from it, and what a_t led to (next.*)."""

    kind: str  # one of contract.EPISODE_KINDS
    seed: int
    task: str  # natural-language instruction stored as LeRobot's per-frame task
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    truth_stage: list[int] = field(default_factory=list)
    truth_grasp: list[bool] = field(default_factory=list)
    retries: int = 0  # failed expert attempts before this one (experts only)

    def add(self, images: dict[str, np.ndarray], state: np.ndarray, action: np.ndarray, reward: float,
            success: bool, stage: int, grasp: bool) -> None:
        """Append frame t: its images and state, the action taken, what it led to, and the truth at t."""
        for cam, img in images.items():
            self.images[cam].append(img)
        self.state.append(np.asarray(state, dtype=np.float32))
        self.action.append(action)
        self.reward.append(float(reward))
        self.success.append(bool(success))
        self.truth_stage.append(int(stage))
        self.truth_grasp.append(bool(grasp))

    def __len__(self) -> int:
        return len(self.action)

    @property
    def succeeded(self) -> bool:
        return any(self.success)

    def frames(self):
        """LeRobot `add_frame` dicts, in order; the last frame is the one marked done."""
        n = len(self)
        for t in range(n):
            frame = {C.image_key(cam): imgs[t] for cam, imgs in self.images.items()}
            frame |= {
                C.STATE: self.state[t].astype(np.float32),
                C.ACTION: self.action[t].astype(np.float32),
                C.REWARD: np.array([self.reward[t]], dtype=np.float32),
                C.SUCCESS: np.array([self.success[t]], dtype=bool),
                C.DONE: np.array([t == n - 1], dtype=bool),
                C.TRUTH_STAGE: np.array([self.truth_stage[t]], dtype=np.int64),
                C.TRUTH_GRASP: np.array([self.truth_grasp[t]], dtype=bool),
                "task": self.task,
            }
            yield frame

    # -- journal (the staging copy a resumed conversion replays) ---------------------------------
    def save(self, path: Path) -> None:
        """Write the episode to `path` (.npz, uncompressed: fast) atomically."""
        arrays = {f"image/{cam}": np.stack(imgs) for cam, imgs in self.images.items()}
        arrays |= {
            "state": np.stack(self.state), "action": np.stack(self.action),
            "reward": np.asarray(self.reward, dtype=np.float32), "success": np.asarray(self.success, dtype=bool),
            "truth_stage": np.asarray(self.truth_stage, dtype=np.int64),
            "truth_grasp": np.asarray(self.truth_grasp, dtype=bool),
        }
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, *, kind: str, seed: int, task: str, retries: int = 0) -> Episode:
        with np.load(path) as z:
            images = {k.removeprefix("image/"): list(z[k]) for k in z.files if k.startswith("image/")}
            return cls(kind=kind, seed=seed, task=task, images=images, state=list(z["state"]),
                       action=list(z["action"]), reward=z["reward"].tolist(), success=z["success"].tolist(),
                       truth_stage=z["truth_stage"].tolist(), truth_grasp=z["truth_grasp"].tolist(),
                       retries=retries)
