"""A folder of video clips (mp4/webm; one episode each) -> a LeRobot dataset ready for annotation.

Instructions come from an index file (a JSON list of {"file", "instruction", ...}, as in DROID's
`index.json`) or one `--task` for every clip. Clips are decoded with PyAV. Every clip is checked
before anything is written: unreadable or empty clips, a clip shorter than `min_frames`, or clips
with different frame rates are errors that name the file. Frames can be resized (shorter side to
`size`, then a centred square crop): the reward model works on square images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stdr_data import contract as C
from stdr_data.episode_columns import write_episode_columns
from stdr_data.writer import StagedDatasetWriter, write_json_atomic

VIDEO_SUFFIXES = (".mp4", ".webm", ".mov", ".mkv", ".avi")


@dataclass(frozen=True)
class Clip:
    path: Path
    instruction: str
    frames: int
    fps: float
    height: int
    width: int


def _probe(path: Path) -> tuple[int, float, int, int]:
    """(frames, fps, height, width) without decoding the whole clip: the container's frame count
    (counted by decoding only where the container does not record it, e.g. some webm) and one
    decoded frame to prove the stream is readable. The conversion decodes each clip once."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ValueError(f"{path}: no video stream")
            stream = container.streams.video[0]
            first = next(container.decode(stream), None)
            if first is None:
                return 0, 0.0, 0, 0
            n = stream.frames or 1 + sum(1 for _ in container.decode(stream))
            return n, float(stream.average_rate or 0), stream.codec_context.height, stream.codec_context.width
    except av.error.FFmpegError as e:
        raise ValueError(f"{path}: unreadable video ({e})") from e


def _square(img: np.ndarray, size: int, cv2) -> np.ndarray:
    """Shorter side to `size`, then the centred size x size crop."""
    h, w = img.shape[:2]
    scale = size / min(h, w)
    img = cv2.resize(img, (max(size, round(w * scale)), max(size, round(h * scale))), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    top, left = (h - size) // 2, (w - size) // 2
    return np.ascontiguousarray(img[top : top + size, left : left + size])


def decode(path: Path, size: int | None = None) -> np.ndarray:
    """All frames of a clip as uint8 (T, H, W, 3); resized and centre-cropped to size x size if given."""
    import av
    import cv2

    frames = []
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                frames.append(_square(frame.to_ndarray(format="rgb24"), size, cv2) if size else
                              frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as e:
        raise ValueError(f"{path}: unreadable video ({e})") from e
    return np.stack(frames)


def find_clips(videos: Path, index: Path | None, task: str | None, min_frames: int = 2) -> list[Clip]:
    videos = Path(videos)
    if not videos.is_dir():
        raise FileNotFoundError(f"{videos} is not a directory of video clips")
    if (index is None) == (task is None):
        raise ValueError("give either --index FILE (an instruction per clip) or --task TEXT (one for all)")
    if index is not None:
        entries = json.loads(Path(index).read_text())
        if not isinstance(entries, list) or not all(isinstance(e, dict) and "file" in e and "instruction" in e
                                                    for e in entries):
            raise ValueError(f"{index}: expected a JSON list of objects with 'file' and 'instruction'")
        pairs = [(videos / e["file"], e["instruction"]) for e in entries]
        missing = [str(p) for p, _ in pairs if not p.exists()]
        if missing:
            raise FileNotFoundError(f"{index} lists clips that do not exist: {', '.join(missing)}")
    else:
        pairs = [(p, task) for p in sorted(videos.iterdir()) if p.suffix.lower() in VIDEO_SUFFIXES]
    if not pairs:
        raise ValueError(f"{videos}: no video clips ({', '.join(VIDEO_SUFFIXES)})")
    clips = []
    for path, instruction in pairs:
        n, fps, h, w = _probe(path)
        if n == 0:
            raise ValueError(f"{path}: the clip has no frames")
        if n < min_frames:
            raise ValueError(f"{path}: {n} frames, fewer than the {min_frames} needed")
        clips.append(Clip(path, instruction, n, fps, h, w))
    rates = {round(c.fps, 3) for c in clips}
    if len(rates) != 1:
        raise ValueError("clips have different frame rates (" + ", ".join(f"{c.path.name}: {c.fps:g}" for c in clips)
                         + "); a LeRobot dataset has one fps: convert them separately")
    return clips


def convert_videos(videos: Path, out: Path, *, index: Path | None = None, task: str | None = None,
                   camera: str = "camera", size: int | None = None, kind: str = "expert", min_frames: int = 2,
                   overwrite: bool = False, vcodec: str | None = None) -> Path:
    from tqdm import tqdm

    from stdr_data.writer import LeRobotAppender

    if kind not in C.EPISODE_KINDS:
        raise ValueError(f"--kind must be one of {', '.join(C.EPISODE_KINDS)}, got {kind!r}")
    clips = find_clips(videos, index, task, min_frames)
    shapes = {(size, size) if size else (c.height, c.width) for c in clips}
    if len(shapes) != 1:
        raise ValueError(f"clips have different sizes {sorted(shapes)}: pass --size to make them square")
    (h, w), fps = shapes.pop(), round(clips[0].fps)
    plan = {"platform": "video", "videos": str(Path(videos).resolve()), "index": str(index) if index else None,
            "task": task, "camera": camera, "size": size, "kind": kind, "vcodec": vcodec}
    writer = StagedDatasetWriter(out, plan, overwrite=overwrite, resumable=False)
    features = {C.image_key(camera): {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}}
    appender = LeRobotAppender(writer.dataset_dir, f"stdr/{Path(out).name}", fps, features, "unknown", vcodec)
    for clip in tqdm(clips, desc="clips", unit="clip"):
        for img in decode(clip.path, size):
            appender.dataset.add_frame({C.image_key(camera): img, "task": clip.instruction})
        appender.dataset.save_episode()
    appender.finalize()

    def finish(root: Path, records: dict) -> None:
        cols = {C.EPISODE_KIND: {}, C.EPISODE_SUCCESS: {}, C.EPISODE_SEED: {}, C.EPISODE_RETRIES: {}, "stdr/source": {}}
        for i, clip in enumerate(clips):
            cols[C.EPISODE_KIND][i] = kind
            cols[C.EPISODE_SUCCESS][i] = kind == "expert"
            cols[C.EPISODE_SEED][i] = -1
            cols[C.EPISODE_RETRIES][i] = 0
            cols["stdr/source"][i] = clip.path.name
        write_episode_columns(root, cols)
        write_json_atomic(root / "meta" / C.STDR_META_FILE, {
            "platform": "video", "task": Path(out).name, "instruction": clips[0].instruction if task else None,
            "cameras": [camera], "image_size": [h, w], "fps": fps, "robot_type": "unknown",
            "clips": [{"file": c.path.name, "instruction": c.instruction, "frames": c.frames} for c in clips],
        })

    return writer.publish({}, finish)
