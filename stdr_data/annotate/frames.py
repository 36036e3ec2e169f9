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
        out = []
        for i in indices:
            img = self.dataset[self._start[episode] + i][self.key]  # C,H,W float in [0, 1]
            out.append((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        return out
