"""An episode recorded from a simulator, before it is written to a dataset."""

from __future__ import annotations

from dataclasses import dataclass, field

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
