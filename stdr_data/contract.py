"""The dataset contract: every feature, episode column and metadata file name stdr reads or writes.

One module owns these names so sources, annotators, the reward model and the viewers agree.
Episode columns follow LeRobot's SARM annotation tool (``sparse_subtask_*`` plus the legacy
unprefixed ``subtask_*``) so LeRobot's own SARM data path reads our labels and we read theirs.
"""

from __future__ import annotations

from typing import Literal

# --- per-frame features -------------------------------------------------------------------
IMAGE_PREFIX = "observation.images."
STATE = "observation.state"
ACTION = "action"
REWARD = "next.reward"  # the environment's own dense reward (the Human-Dense baseline)
SUCCESS = "next.success"
DONE = "next.done"
TRUTH_STAGE = "truth.stage_index"  # simulator ground truth; never a training label unless asked
TRUTH_GRASP = "truth.grasp"
STAGE = "stage_index"  # the active pseudo-label, written by an annotator
GRASP = "grasp"  # the grasp label used to train the grasp gate

# --- per-episode columns (LeRobot episode metadata) -------------------------------------
SUBTASK_SUFFIXES = (
    "subtask_names",
    "subtask_start_times",
    "subtask_end_times",
    "subtask_start_frames",
    "subtask_end_frames",
)
SPARSE_PREFIX = "sparse_"  # the active labels, as LeRobot's SARM annotation tool names them
TRUTH_PREFIX = "truth_"  # simulator truth kept beside the active labels
EPISODE_KIND = "stdr/kind"
EPISODE_SEED = "stdr/seed"
EPISODE_RETRIES = "stdr/retries"
EPISODE_SUCCESS = "stdr/success"
EPISODE_ANNOTATOR = "stdr/annotator"
EPISODE_FAILURE_KIND = "stdr/failure_kind"  # scripted near misses: stop-early, miss-grasp, ... ("" otherwise)

# policy: rollouts of a learned policy (recipes.record_policy), the failed ones are hard negatives
EpisodeKind = Literal["expert", "random", "failure", "policy"]
EPISODE_KINDS: tuple[str, ...] = ("expert", "random", "failure", "policy")

# --- per-dataset metadata files (under meta/) -------------------------------------------
STDR_META_FILE = "stdr.json"
SARM_PROPORTIONS_FILE = "temporal_proportions_sparse.json"  # read by LeRobot's SARM model


def image_key(camera: str) -> str:
    return f"{IMAGE_PREFIX}{camera}"


def camera_of(key: str) -> str:
    return key.removeprefix(IMAGE_PREFIX)


def frame_features(
    cameras: list[str], height: int, width: int, state_dim: int, action_dim: int
) -> dict[str, dict]:
    """LeRobot feature spec for a simulator-made dataset (images as video, truth labels)."""
    features: dict[str, dict] = {
        image_key(cam): {
            "dtype": "video",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        for cam in cameras
    }
    features |= {
        STATE: {"dtype": "float32", "shape": (state_dim,), "names": None},
        ACTION: {"dtype": "float32", "shape": (action_dim,), "names": None},
        REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        SUCCESS: {"dtype": "bool", "shape": (1,), "names": None},
        DONE: {"dtype": "bool", "shape": (1,), "names": None},
        TRUTH_STAGE: {"dtype": "int64", "shape": (1,), "names": None},
        TRUTH_GRASP: {"dtype": "bool", "shape": (1,), "names": None},
    }
    return features


def subtask_columns(prefix: str) -> list[str]:
    return [f"{prefix}{suffix}" for suffix in SUBTASK_SUFFIXES]
