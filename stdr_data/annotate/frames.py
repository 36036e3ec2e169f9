"""Camera frames of a dataset's episodes, decoded by LeRobot (uint8, H x W x 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stdr_data import contract as C


class DatasetFrames:
    def __init__(self, root: Path, camera: str | None = None) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root = Path(root)
        self.dataset = LeRobotDataset(f"local/{self.root.name}", root=self.root)
        cams = [C.camera_of(k) for k in self.dataset.meta.video_keys + self.dataset.meta.image_keys]
        if not cams:
            raise ValueError(f"{self.root}: the dataset has no images to annotate")
        if camera is not None and camera not in cams:
            raise ValueError(f"{self.root}: no camera {camera!r}; it has {', '.join(cams)}")
        self.camera = camera or cams[0]
        self.key = C.image_key(self.camera)
        eps = self.dataset.meta.episodes
        self._start = {int(e): int(s) for e, s in zip(eps["episode_index"], eps["dataset_from_index"], strict=True)}
        self._length = {int(e): int(n) for e, n in zip(eps["episode_index"], eps["length"], strict=True)}

    @property
    def episodes(self) -> list[int]:
        return sorted(self._length)

    def length(self, episode: int) -> int:
        return self._length[episode]

    def fetch(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        n = self._length[episode]
        bad = [i for i in indices if not 0 <= i < n]
        if bad:
            raise ValueError(f"{self.root}: episode {episode} has frames 0..{n - 1}, asked for {bad}")
        if self.key in self.dataset.meta.video_keys and indices:
            return self._decode(episode, indices)
        out = []
        for i in indices:
            img = self.dataset[self._start[episode] + i][self.key]  # C,H,W float in [0, 1]
            out.append((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        return out

    def _decode(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        """All asked frames of one episode in one pass of LeRobot's video decoder (the same frames
        as item-by-item access, which seeks and decodes again for every frame)."""
        from lerobot.datasets.video_utils import decode_video_frames

        ds = self.dataset
        ep = ds.meta.episodes[episode]
        start = float(ep[f"videos/{self.key}/from_timestamp"])
        path = ds.root / ds.meta.get_video_file_path(episode, self.key)
        order = np.argsort(indices)
        stamps = [start + indices[j] / ds.fps for j in order]
        frames = decode_video_frames(path, stamps, ds.tolerance_s, ds._video_backend, return_uint8=True)
        frames = frames.permute(0, 2, 3, 1).numpy()
        out: list[np.ndarray] = [None] * len(indices)  # type: ignore[list-item]
        for k, j in enumerate(order):
            out[j] = np.ascontiguousarray(frames[k])
        return out
