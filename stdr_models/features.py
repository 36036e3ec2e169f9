"""Frame features of a dataset, computed once with a frozen encoder and cached on disk.

The cache is keyed by the frames' content (`frames_fingerprint`: the camera's video files and
where each episode sits in them, not the labels, so relabelling a dataset with `stdr-data annotate`
re-encodes nothing), the encoder (and whether it is pretrained), the image size, the camera and the
view: `plain` frames, plus the `weak` and `strong` augmentations the progress network's consistency
loss compares (`weak1`, `strong1`, ...: more draws of them, a small bank). Training reads features
from here; it never re-encodes a frame.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stdr_data import contract as C

AUGMENT_VERSION = "aug-v1"
CONSISTENCY_DRAWS = 2  # weak/strong pairs per frame in the bank L_cons samples from


def consistency_views(draws: int = CONSISTENCY_DRAWS) -> tuple[str, ...]:
    """("weak", "strong", "weak1", "strong1", ...): `draws` augmentation pairs of every frame."""
    return tuple(f"{v}{d or ''}" for d in range(draws) for v in ("weak", "strong"))


VIEWS = ("plain", *consistency_views())


def default_cache_dir() -> Path:
    root = os.environ.get("STDR_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "stdr"
    return Path(root) / "features"


def dataset_fingerprint(root: Path) -> str:
    """Content fingerprint of a LeRobot dataset: its info, episode table and the bytes of its data
    and video files (size plus a hash of their first and last 64 KiB)."""
    root = Path(root)
    h = hashlib.sha256()
    for rel in ("meta/info.json",):
        h.update((root / rel).read_bytes())
    for sub in ("data", "videos", "meta/episodes"):
        _hash_files(h, root, root / sub)
    return h.hexdigest()[:16]


def _hash_files(h, root: Path, folder: Path) -> None:
    """Every file below `folder` into `h`: its path, size and first and last 64 KiB."""
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            size = f.stat().st_size
            h.update(f"{f.relative_to(root)}:{size}".encode())
            with open(f, "rb") as fh:
                h.update(fh.read(65536))
                if size > 65536:
                    fh.seek(-65536, os.SEEK_END)
                    h.update(fh.read(65536))


def frames_fingerprint(root: Path, camera: str) -> str:
    """Fingerprint of one camera's frames: its feature spec, its video files (size plus the first
    and last 64 KiB) and each episode's place in them. Labels, episode columns and the other
    per-frame data do not enter it. Image (non-video) features live in the data files, so they
    fall back to the whole dataset's fingerprint."""
    from stdr_data.episode_columns import read_episode_table

    root = Path(root)
    key = C.image_key(camera)
    info = json.loads((root / "meta" / "info.json").read_text())
    feature = info["features"].get(key)
    if feature is None or feature.get("dtype") != "video":
        return dataset_fingerprint(root)
    h = hashlib.sha256(json.dumps([key, feature, info.get("fps"), info.get("video_path")], sort_keys=True,
                                  default=str).encode())
    _hash_files(h, root, root / "videos" / key)
    table = read_episode_table(root)
    cols = ["episode_index", "length", *(f"videos/{key}/{c}" for c in ("chunk_index", "file_index",
                                                                      "from_timestamp", "to_timestamp"))]
    h.update(table[[c for c in cols if c in table.columns]].to_csv(index=False).encode())
    return h.hexdigest()[:16]


def augment(frames: np.ndarray, view: str, seed: int) -> np.ndarray:
    """Deterministic image augmentations (uint8 N x H x W x 3): weak = small shift + brightness,
    strong = random resized crop + colour jitter + noise."""
    import cv2

    if view == "plain":
        return frames
    base = view.rstrip("0123456789")
    draw = int(view[len(base):] or 0)
    # draw 0 keeps the seed of the single-pair cache (aug-v1); later draws are independent streams
    rng = np.random.default_rng(seed if draw == 0 else [seed, draw])
    view = base
    out = np.empty_like(frames)
    n, h, w, _ = frames.shape
    for i in range(n):
        img = frames[i].astype(np.float32)
        if view == "weak":
            dy, dx = rng.integers(-4, 5, size=2)
            img = np.roll(img, (int(dy), int(dx)), axis=(0, 1))
            img *= rng.uniform(0.9, 1.1)
        elif view == "strong":
            s = rng.uniform(0.8, 1.0)
            ch, cw = int(h * s), int(w * s)
            y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
            img = cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
            img = img * rng.uniform(0.7, 1.3, size=3) + rng.uniform(-20, 20)
            img += rng.normal(0, 8, size=img.shape)
        else:
            raise ValueError(f"unknown view {view!r}")
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


@dataclass
class EpisodeData:
    """One episode's features and labels, ready for training or evaluation."""

    episode: int
    kind: str
    feats: dict[str, np.ndarray]  # view -> (T, D) float32
    stage: np.ndarray | None  # (T,) training labels (active annotation or truth)
    grasp: np.ndarray | None  # (T,) bool
    truth_stage: np.ndarray | None
    success: np.ndarray  # (T,) bool (next.success)
    failure_kind: str = ""  # scripted near misses: stop-early, miss-grasp, drop, wrong-goal, overshoot

    def __len__(self) -> int:
        return len(self.feats["plain"])


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if frames.shape[1] == size and frames.shape[2] == size:
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def encode_dataset(root: Path, *, encoder: str, pretrained: bool, image_size: int, camera: str,
                   views: tuple[str, ...] = ("plain",), device: str = "cpu", cache_dir: Path | None = None,
                   progress: bool = True) -> dict[str, dict[int, np.ndarray]]:
    """view -> episode -> (T, D) features, from the cache when present."""
    from tqdm import tqdm

    from stdr_data.annotate.frames import DatasetFrames
    from stdr_models.encoders import FrozenEncoder

    root = Path(root)
    cache = Path(cache_dir or default_cache_dir())
    cache.mkdir(parents=True, exist_ok=True)
    fp = frames_fingerprint(root, camera)
    out: dict[str, dict[int, np.ndarray]] = {}
    todo = []
    for view in views:
        key = hashlib.sha256(json.dumps([fp, encoder, pretrained, image_size, camera, view, AUGMENT_VERSION])
                             .encode()).hexdigest()[:24]
        path = cache / f"{root.name}-{key}.npz"
        if path.exists():
            with np.load(path) as z:
                out[view] = {int(k.removeprefix("ep")): z[k] for k in z.files}
        else:
            todo.append((view, path))
    if not todo:
        return out
    frames_src = DatasetFrames(root, camera)
    enc = FrozenEncoder(encoder, pretrained=pretrained, device=device)
    results: dict[str, dict[int, np.ndarray]] = {view: {} for view, _ in todo}
    for ep in tqdm(frames_src.episodes, desc=f"encoding {root.name}", unit="ep", disable=not progress):
        frames = _resize(np.stack(frames_src.fetch(ep, list(range(frames_src.length(ep))))), image_size)
        for view, _ in todo:
            results[view][ep] = enc.encode(augment(frames, view, seed=ep)).astype(np.float32)
    for view, path in todo:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **{f"ep{ep}": v for ep, v in results[view].items()})
        os.replace(tmp, path)
        out[view] = results[view]
    return out


def load_episodes(root: Path, *, encoder: str, pretrained: bool, image_size: int, camera: str,
                  labels: str = "active", views: tuple[str, ...] = ("plain",), device: str = "cpu",
                  cache_dir: Path | None = None, progress: bool = True) -> list[EpisodeData]:
    """Features + labels of every episode. `labels`: "active" (stage_index, from an annotator),
    "truth" (the simulator's), a stored annotation's name, or "none" (evaluation data without
    labels); resolved by `stdr_data.annotate.apply.resolve_labels`, as train_reward's config is."""
    from stdr_data.annotate.apply import frame_table, has_feature, named_labels, resolve_labels
    from stdr_data.episode_columns import read_episode_table

    root = Path(root)
    choice = None if labels == "none" else resolve_labels(root, labels)  # before encoding: a bad name fails fast
    feats = encode_dataset(root, encoder=encoder, pretrained=pretrained, image_size=image_size, camera=camera,
                           views=views, device=device, cache_dir=cache_dir, progress=progress)
    table = read_episode_table(root)
    stage = None if choice is None else named_labels(root, choice.name)
    k = len(choice.stage_names) if choice is not None else 0
    if stage is not None and (bad := [e for e, lab in stage.items() if len(lab) and lab.max() >= k]):
        raise ValueError(f"{root}: labels {labels!r} of episode(s) {bad[:10]} go past its {k} stages")
    truth = named_labels(root, "truth") if has_feature(root, C.TRUTH_STAGE) else None
    # grasp labels from the same source as the stage labels: truth labels take the simulator's contacts,
    # annotations the annotation's `grasp` column (falling back to the other where only one exists)
    order = (C.TRUTH_GRASP, C.GRASP) if choice is not None and choice.name == "truth" else (C.GRASP, C.TRUTH_GRASP)
    grasp_col = next((c for c in order if has_feature(root, c)), None)
    cols = [c for c in (grasp_col, C.SUCCESS) if c and has_feature(root, c)]
    frames = frame_table(root, cols)
    out = []
    for ep, g in frames.groupby("episode_index"):
        g = g.sort_values("frame_index")
        ep = int(ep)
        n = len(g)
        out.append(EpisodeData(
            episode=ep,
            kind=str(table.loc[ep, C.EPISODE_KIND]) if C.EPISODE_KIND in table.columns else "expert",
            feats={v: feats[v][ep] for v in views},
            stage=stage[ep] if stage is not None else None,
            grasp=np.stack(g[grasp_col].to_numpy()).reshape(-1).astype(bool) if grasp_col else None,
            truth_stage=truth[ep] if truth is not None else None,
            success=(np.stack(g[C.SUCCESS].to_numpy()).reshape(-1).astype(bool) if C.SUCCESS in cols
                     else np.zeros(n, dtype=bool)),
            failure_kind=(str(table.loc[ep, C.EPISODE_FAILURE_KIND] or "")
                          if C.EPISODE_FAILURE_KIND in table.columns else ""),
        ))
    return out


def windows(feats: np.ndarray, length: int) -> np.ndarray:
    """(T, D) -> (T, L, D): the window ending at each frame, padded at the start with frame 0 (as
    LeRobot's delta_timestamps clamp to the episode start)."""
    idx = np.arange(len(feats))[:, None] + np.arange(1 - length, 1)[None, :]
    return feats[np.clip(idx, 0, None)]
