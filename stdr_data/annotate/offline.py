"""Annotators that need no VLM.

- `oracle`: copies the simulator's `truth.stage_index` (the upper bound, and the way to train the
  reward model before any VLM is involved).
- `changepoint`: splits each episode into K stages along time from frame embeddings of the offline
  EfficientNet-Lite0 encoder: the K-segment partition that minimises the within-segment variance
  (exact dynamic programming over contiguous segments, so labels are monotone by construction),
  computed on PCA-reduced features of up to `max_frames` evenly spaced frames. The embeddings come
  from the feature cache `recipes.train_reward` reads (`cached_embeddings`), so a dataset's frames
  are encoded once for annotation and training together.
"""

from __future__ import annotations

import numpy as np

from stdr_data.annotate.frames import DatasetFrames


def optimal_segments(x: np.ndarray, k: int, min_len: int = 1) -> list[int]:
    """Start indices of the K contiguous segments of rows of `x` minimising the total squared
    deviation from each segment's mean (the first start is 0)."""
    t = len(x)
    if k < 1 or k * min_len > t:
        raise ValueError(f"cannot split {t} frames into {k} segments of at least {min_len}")
    s = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    q = np.concatenate([[0.0], np.cumsum((x**2).sum(axis=1))])
    gram = s @ s.T
    sq = np.diag(gram)
    idx = np.arange(t + 1)
    n = idx[None, :] - idx[:, None]  # n[i, j] = j - i
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = (q[None, :] - q[:, None]) - (sq[None, :] + sq[:, None] - 2 * gram) / n
    cost[n < min_len] = np.inf
    best = np.full((k + 1, t + 1), np.inf)
    arg = np.zeros((k + 1, t + 1), dtype=int)
    best[0, 0] = 0.0
    for m in range(1, k + 1):
        total = best[m - 1][:, None] + cost  # [i, j]: first m-1 segments end at i, segment m is [i, j)
        arg[m] = np.argmin(total, axis=0)
        best[m] = total[arg[m], idx]
    starts, j = [], t
    for m in range(k, 0, -1):
        i = arg[m, j]
        starts.append(int(i))
        j = i
    return starts[::-1]


def cached_embeddings(frames: DatasetFrames, encoder: str = "efficientnet-lite0", device: str = "cpu",
                      cache_dir=None, progress: bool = True) -> dict[int, np.ndarray]:
    """episode -> (T, D) pretrained embeddings of every frame of `frames.camera` at the dataset's own
    size, from (or into) the feature cache that training reads (stdr_models.features)."""
    from stdr_models.features import encode_dataset

    size = int(frames.dataset.meta.features[frames.key]["shape"][0])
    return encode_dataset(frames.root, encoder=encoder, pretrained=True, image_size=size, camera=frames.camera,
                          views=("plain",), device=device, cache_dir=cache_dir, progress=progress)["plain"]


def sample_indices(n: int, max_frames: int) -> np.ndarray:
    """Up to `max_frames` evenly spaced frame indices of an n-frame episode."""
    return np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))


def pca_embeddings(feats: np.ndarray, dims: int) -> np.ndarray:
    """Per-episode standardised embeddings reduced to their first `dims` principal components."""
    feats = (feats - feats.mean(0)) / (feats.std(0) + 1e-6)
    u, sv, _ = np.linalg.svd(feats - feats.mean(0), full_matrices=False)
    return u[:, :dims] * sv[:dims]


class ChangePointAnnotator:
    name = "changepoint"

    def __init__(self, k: int, *, encoder: str = "efficientnet-lite0", max_frames: int = 64, pca_dims: int = 16,
                 device: str = "cpu", embeddings: dict[int, np.ndarray] | None = None) -> None:
        """`embeddings` (episode -> per-frame features, e.g. `cached_embeddings`) skip the encoder."""
        if k < 1:
            raise ValueError(f"K must be >= 1, got {k}")
        self.k, self.max_frames, self.pca_dims = k, max_frames, pca_dims
        self.encoder_name, self.embeddings = encoder, embeddings
        self.encoder = None
        if embeddings is None:
            from stdr_models.encoders import FrozenEncoder

            self.encoder = FrozenEncoder(encoder, device=device)

    def info(self) -> dict:
        return {"annotator": self.name, "encoder": self.encoder_name, "k": self.k,
                "max_frames": self.max_frames, "pca_dims": self.pca_dims}

    def segment(self, frames: DatasetFrames, episode: int) -> np.ndarray:
        n = frames.length(episode)
        if n < self.k:
            raise ValueError(f"episode {episode} has {n} frames, fewer than K={self.k}")
        idx = sample_indices(n, self.max_frames)
        if self.embeddings is not None:
            feats = np.asarray(self.embeddings[episode], dtype=np.float32)[idx]
        else:
            feats = self.encoder.encode(np.stack(frames.fetch(episode, idx.tolist())))
        z = pca_embeddings(feats, self.pca_dims)
        starts = optimal_segments(z, self.k, min_len=1 if len(idx) < 2 * self.k else 2)
        labels = np.zeros(n, dtype=np.int64)
        for stage, s in enumerate(starts[1:], start=1):
            labels[idx[s]:] = stage  # a boundary sits at the first sampled frame of the new stage
        return labels


def oracle_labels(root) -> dict[int, np.ndarray]:
    from stdr_data.annotate.apply import named_labels

    return named_labels(root, "truth")
