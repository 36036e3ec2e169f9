"""Stage labels from the robot's own signals: gripper close/open events and arm motion.

Robot datasets carry more than pixels: `observation.state` and `action` hold the gripper's opening
and command and the arm's position. Gripper events and the arm's slow-downs are the classic
boundaries of manipulation stages (reach -> grasp -> move -> place), and they cost nothing to read.

- `proprio`: per frame, the standardised arm position, its velocity and speed, and the gripper
  command (or opening); the K-segment change-point partition of those signals (the same exact
  dynamic programme as `changepoint`), with every gripper close/open event forced to be a boundary
  (when there are fewer events than K - 1; the programme places the other boundaries).
- `visual+proprio`: the same programme over the joined, standardised signals: the change-point
  annotator's PCA-reduced frame embeddings beside the proprio signals.

Which state/action columns are which is named per platform in `LAYOUTS` (MetaWorld, ManiSkill,
Franka Kitchen); any other LeRobot dataset with state works through `--state-key` and
`--gripper-index`. The gripper also gives grasp labels (the grasp gate's training target) where a
dataset has no simulator contacts: "grasping" = the gripper is commanded closed (or is more than
half closed) and the fingers have stopped closing, i.e. they are held open by an object.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from stdr_data import contract as C
from stdr_data.annotate.offline import optimal_segments


@dataclass(frozen=True)
class ProprioLayout:
    """Where a platform's state and action keep the arm and the gripper."""

    state_key: str = C.STATE
    arm: tuple[int, ...] | None = None  # state indices of the arm (end-effector position or joints); None: all
    gripper_index: int | None = None  # state index of the gripper opening (grows as it opens)
    action_gripper_index: int | None = None  # action index of the gripper command
    action_close_sign: float = 1.0  # the command's sign when closing

    def describe(self) -> dict:
        return {"state_key": self.state_key, "arm": list(self.arm) if self.arm is not None else None,
                "gripper_index": self.gripper_index, "action_gripper_index": self.action_gripper_index,
                "action_close_sign": self.action_close_sign}


LAYOUTS: dict[str, ProprioLayout] = {
    # obs = hand xyz | gripper opening (1 open .. 0 closed) | objects | previous frame | goal;
    # action = dxyz | grip (+1 close)
    "metaworld": ProprioLayout(arm=(0, 1, 2), gripper_index=3, action_gripper_index=3, action_close_sign=1.0),
    # state = Panda qpos (7 arm joints, 2 fingers) | qvel | task extras;
    # action (pd_ee_delta_pos) = dxyz | grip (-1 close)
    "maniskill": ProprioLayout(arm=tuple(range(7)), gripper_index=7, action_gripper_index=3, action_close_sign=-1.0),
    # obs = Franka qpos (7 arm joints, 2 fingers) | qvel | objects; action = joint velocities (finger: -1 close)
    "kitchen": ProprioLayout(arm=tuple(range(7)), gripper_index=7, action_gripper_index=7, action_close_sign=-1.0),
}


def layout_for(platform: str | None, *, state_key: str | None = None,
               gripper_index: int | None = None) -> ProprioLayout:
    """The platform's layout, with `--state-key` / `--gripper-index` overriding it (other robots:
    the whole state is the arm except the gripper column; no gripper command is read)."""
    base = LAYOUTS.get(platform or "")
    if base is None:
        base = ProprioLayout()
    if state_key is not None and state_key != base.state_key:
        base = ProprioLayout(state_key=state_key)  # another robot's key: nothing of the platform's applies
    if gripper_index is not None:
        base = replace(base, gripper_index=gripper_index, action_gripper_index=None if platform not in LAYOUTS
                       else base.action_gripper_index)
    return base


def _smooth(x: np.ndarray, width: int = 5) -> np.ndarray:
    if len(x) < width:
        return x
    k = np.ones(width) / width
    pad = np.pad(x, ((width // 2, width // 2), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, i], k, mode="valid") for i in range(x.shape[1])], axis=1)


def _standardise(x: np.ndarray) -> np.ndarray:
    """One scale for the whole block (so a motionless axis stays small), centred per column."""
    s = float(x.std())
    return (x - x.mean(0)) / s if s > 1e-9 else np.zeros_like(x)


@dataclass
class ProprioSignals:
    arm: np.ndarray  # (T, d) arm coordinates
    velocity: np.ndarray  # (T, d) smoothed
    speed: np.ndarray  # (T,)
    closedness: np.ndarray | None  # (T,) 0 open .. 1 most closed in the episode (from the state)
    command: np.ndarray | None  # (T,) 1 while the gripper is commanded closed (from the action)

    @property
    def closing(self) -> np.ndarray | None:
        """1 while closed: the command where there is one, else the opening past half its range."""
        if self.command is not None:
            return self.command
        return None if self.closedness is None else (self.closedness > 0.5).astype(float)


def signals(state: np.ndarray, action: np.ndarray | None, layout: ProprioLayout) -> ProprioSignals:
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 2:
        raise ValueError(f"{layout.state_key}: expected a (T, D) state, got shape {state.shape}")
    d = state.shape[1]
    if layout.gripper_index is not None and not -d <= layout.gripper_index < d:
        raise ValueError(f"--gripper-index {layout.gripper_index} is outside {layout.state_key}'s {d} columns")
    if layout.arm is not None:
        arm_idx = [i for i in layout.arm if i < d]
    else:
        arm_idx = [i for i in range(d) if layout.gripper_index is None or i != layout.gripper_index % d]
    if not arm_idx:
        raise ValueError(f"{layout.state_key} has no arm columns to read motion from")
    arm = state[:, arm_idx]
    vel = _smooth(np.gradient(arm, axis=0)) if len(arm) > 1 else np.zeros_like(arm)
    closedness = None
    if layout.gripper_index is not None:
        w = state[:, layout.gripper_index]
        span = float(w.max() - w.min())
        closedness = (w.max() - w) / span if span > 1e-6 else np.zeros(len(w))
    command = None
    if action is not None and layout.action_gripper_index is not None:
        action = np.asarray(action, dtype=np.float64)
        if action.ndim == 2 and layout.action_gripper_index < action.shape[1]:
            command = (action[:, layout.action_gripper_index] * layout.action_close_sign > 0).astype(float)
    return ProprioSignals(arm, vel, np.linalg.norm(vel, axis=1), closedness, command)


def gripper_events(sig: ProprioSignals) -> list[int]:
    """Frames where the gripper starts closing or opening (the first frame of the new state)."""
    c = sig.closing
    if c is None or len(c) < 2:
        return []
    return [int(t) for t in np.flatnonzero(np.diff(c) != 0) + 1]


def speed_minima(sig: ProprioSignals, depth: float = 0.5) -> list[int]:
    """Frames where the arm's speed has a local minimum below `depth` x the episode's peak speed."""
    s = sig.speed
    if len(s) < 3 or s.max() <= 0:
        return []
    inner = (s[1:-1] <= s[:-2]) & (s[1:-1] < s[2:]) & (s[1:-1] < depth * s.max())
    return [int(t) for t in np.flatnonzero(inner) + 1]


def grasp_labels(sig: ProprioSignals) -> np.ndarray | None:
    """Per frame: is the gripper closed on something? Closed (commanded, or past half its range)
    and the fingers no longer closing; None when the dataset has no gripper signal."""
    c = sig.closing
    if c is None:
        return None
    held = c > 0.5
    if sig.closedness is not None:
        rate = np.r_[0.0, np.diff(sig.closedness)]
        held &= (sig.closedness > 0.3) & (rate < 0.02)  # fingers stopped: held open by the object
    return held


def proprio_features(sig: ProprioSignals) -> np.ndarray:
    """(T, F) standardised signals the change-point programme partitions (each block weighs about 1)."""
    d = sig.arm.shape[1]
    parts = [_standardise(sig.arm) / np.sqrt(d), _standardise(sig.velocity) / np.sqrt(d),
             _standardise(sig.speed[:, None])]
    closing = sig.closing
    if closing is not None:
        parts.append(_standardise(closing[:, None]))
    return np.concatenate(parts, axis=1)


def _segment_cost(x: np.ndarray, starts: list[int], end: int) -> float:
    total = 0.0
    for s, e in zip(starts, [*starts[1:], end], strict=True):
        seg = x[s:e]
        total += float(((seg - seg.mean(0)) ** 2).sum())
    return total


def anchored_segments(x: np.ndarray, k: int, anchors: list[int], min_len: int = 2) -> list[int]:
    """Start indices of the best K-segment partition of `x` whose boundaries include `anchors`
    (used only when they fit: at most K - 1 of them, none within `min_len` of an end or another)."""
    t = len(x)
    min_len = min_len if k * min_len <= t else 1
    anchors = sorted({a for a in anchors if min_len <= a <= t - min_len})
    if anchors and (len(anchors) > k - 1 or np.any(np.diff([0, *anchors, t]) < min_len)):
        anchors = []
    cuts = [0, *anchors, t]
    pieces = len(cuts) - 1
    extra = k - pieces
    best: tuple[float, list[int] | None] = (np.inf, None)
    for alloc in itertools.product(range(extra + 1), repeat=pieces):
        if sum(alloc) != extra:
            continue
        starts: list[int] = []
        for (lo, hi), a in zip(itertools.pairwise(cuts), alloc, strict=True):
            if (a + 1) * min_len > hi - lo:
                break
            starts += [lo + s for s in optimal_segments(x[lo:hi], a + 1, min_len=min_len)]
        else:
            cost = _segment_cost(x, starts, t)
            if cost < best[0]:
                best = (cost, starts)
    if best[1] is None:
        return optimal_segments(x, k, min_len=1)
    return best[1]


def labels_from_starts(starts: list[int], n: int) -> np.ndarray:
    labels = np.zeros(n, dtype=np.int64)
    for stage, s in enumerate(starts[1:], start=1):
        labels[s:] = stage
    return labels


class ProprioAnnotator:
    """`proprio` (signals only) or `visual+proprio` (with `visual`, a function episode -> (T, F)
    standardised visual features, e.g. `VisualFeatures`)."""

    def __init__(self, k: int, layout: ProprioLayout, *, visual=None, visual_weight: float = 1.0) -> None:
        if k < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        self.k, self.layout, self.visual, self.visual_weight = k, layout, visual, visual_weight
        self.name = "visual+proprio" if visual is not None else "proprio"

    def info(self) -> dict:
        out = {"annotator": self.name, "k": self.k, "layout": self.layout.describe(),
               "boundaries": "change points of arm position/velocity/speed and gripper command; gripper "
                             "close/open events forced"}
        if self.visual is not None:
            out |= {"visual_weight": self.visual_weight, **self.visual.info()}
        return out

    def segment(self, episode: int, state: np.ndarray, action: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """(labels, details: events, speed minima, grasp labels) of one episode."""
        n = len(state)
        if n < self.k:
            raise ValueError(f"episode {episode} has {n} frames, fewer than K={self.k}")
        sig = signals(state, action, self.layout)
        x = proprio_features(sig)
        if self.visual is not None:
            x = np.concatenate([x, self.visual_weight * self.visual(episode, n)], axis=1)
        events = gripper_events(sig)
        starts = anchored_segments(x, self.k, events)
        return labels_from_starts(starts, n), {"events": events, "speed_minima": speed_minima(sig),
                                               "grasp": grasp_labels(sig)}


class VisualFeatures:
    """The change-point annotator's frame embeddings (PCA of EfficientNet-Lite0 features on up to
    `max_frames` evenly spaced frames), held to every frame and standardised as one block. The
    embeddings come from the feature cache (`offline.cached_embeddings`), shared with training."""

    def __init__(self, frames, *, encoder: str = "efficientnet-lite0", max_frames: int = 64, pca_dims: int = 16,
                 device: str = "cpu") -> None:
        from stdr_data.annotate.offline import cached_embeddings

        self.frames, self.encoder, self.max_frames, self.pca_dims = frames, encoder, max_frames, pca_dims
        self.embeddings = cached_embeddings(frames, encoder, device)

    def info(self) -> dict:
        return {"encoder": self.encoder, "max_frames": self.max_frames, "pca_dims": self.pca_dims,
                "camera": self.frames.camera}

    def __call__(self, episode: int, n: int) -> np.ndarray:
        from stdr_data.annotate.offline import pca_embeddings, sample_indices

        idx = sample_indices(n, self.max_frames)
        z = pca_embeddings(np.asarray(self.embeddings[episode], dtype=np.float32)[idx], self.pca_dims)
        held = z[np.searchsorted(idx, np.arange(n), side="right") - 1]  # each frame takes the last sampled one
        return _standardise(held)
