"""A folder of video clips (mp4/webm; one episode each) -> a LeRobot dataset ready for annotation.

Instructions come from an index file (a JSON list of {"file", "instruction", ...}, as in DROID's
`index.json`) or one `--task` for every clip. Clips are decoded with PyAV. Every clip is checked
before anything is written: unreadable or empty clips, a clip shorter than `min_frames`, or clips
with different frame rates are errors that name the file. Frames can be resized (shorter side to
`size`, then a centred square crop): the reward model works on square images.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stdr_data import contract as C
from stdr_data.episode_columns import write_episode_columns
from stdr_data.writer import StagedDatasetWriter, write_json_atomic

log = logging.getLogger(__name__)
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


def _read_index(index: Path) -> list[dict]:
    """The index's entries, each checked: a JSON list of objects with a non-empty string "file"
    and "instruction"; a clip listed twice is an error. Errors name the file and the entry."""
    index = Path(index)
    if not index.is_file():
        raise FileNotFoundError(f"--index {index}: no such file")
    try:
        entries = json.loads(index.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"--index {index} is not JSON ({e}): expected a list of "
                         '{"file": ..., "instruction": ...}') from None
    if not isinstance(entries, list):
        raise ValueError(f"--index {index}: expected a JSON list of objects with 'file' and 'instruction', "
                         f"got a {type(entries).__name__}")
    if not entries:
        raise ValueError(f"--index {index} lists no clips (an empty list)")
    seen: dict[str, int] = {}
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise ValueError(f"--index {index}: entry {i} is a {type(e).__name__}, expected an object with "
                             "'file' and 'instruction'")
        for key in ("file", "instruction"):
            if not isinstance(e.get(key), str) or not e[key].strip():
                raise ValueError(f"--index {index}: entry {i} ({json.dumps(e)[:120]}): {key!r} must be a non-empty "
                                 f"string, got {e.get(key)!r}")
        norm = os.path.normpath(e["file"])
        if norm in seen:
            raise ValueError(f"--index {index}: {e['file']!r} is listed twice (entries {seen[norm]} and {i})")
        seen[norm] = i
    return entries


def _inside(videos: Path, file: str, index: Path, allow_outside: bool) -> Path:
    """`videos / file`, refused when `file` leaves the folder (absolute or `..`) unless allowed."""
    norm = os.path.normpath(file)
    if not allow_outside and (os.path.isabs(norm) or norm == ".." or norm.startswith(".." + os.sep)):
        raise ValueError(f"--index {index}: {file!r} is outside --videos {videos}; move the clip into the folder "
                         "or pass --allow-outside-videos")
    return videos / file


def find_clips(videos: Path, index: Path | None, task: str | None, min_frames: int = 2,
               allow_outside: bool = False) -> list[Clip]:
    """The clips to convert, each probed. `Clip.path` is `videos / file` with `file` as the index
    gives it (what provenance records)."""
    videos = Path(videos)
    if not videos.is_dir():
        raise FileNotFoundError(f"--videos {videos} is not a directory of video clips")
    if (index is None) == (task is None):
        raise ValueError("give either --index FILE (an instruction per clip) or --task TEXT (one for all)")
    if task is not None and not task.strip():
        raise ValueError("--task must be a non-empty instruction")
    if index is not None:
        entries = _read_index(index)
        pairs = [(_inside(videos, e["file"], index, allow_outside), e["instruction"]) for e in entries]
        missing = [str(p) for p, _ in pairs if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{index} lists clips that do not exist: {', '.join(missing)}")
        listed = {p.resolve() for p, _ in pairs}
        unlisted = [p.name for p in sorted(videos.iterdir())
                    if p.suffix.lower() in VIDEO_SUFFIXES and p.resolve() not in listed]
        if unlisted:
            log.warning("%s: %d clip(s) in %s are not in the index and are left out: %s", index, len(unlisted),
                        videos, ", ".join(unlisted[:10]))
    else:
        pairs = [(p, task) for p in sorted(videos.iterdir()) if p.suffix.lower() in VIDEO_SUFFIXES]
    if not pairs:
        raise ValueError(f"--videos {videos}: no video clips ({', '.join(VIDEO_SUFFIXES)})")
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
                   overwrite: bool = False, vcodec: str | None = None, allow_outside: bool = False) -> Path:
    """`size`: None keeps the clips' native size; otherwise shorter side to `size`, centre-cropped
    square, within the simulator sources' bounds (`render.check_size`)."""
    from tqdm import tqdm

    from stdr_data.render import check_size
    from stdr_data.writer import LeRobotAppender

    if kind not in C.EPISODE_KINDS:
        raise ValueError(f"--kind must be one of {', '.join(C.EPISODE_KINDS)}, got {kind!r}")
    if size is not None:
        try:
            check_size(size)
        except ValueError as e:
            raise ValueError(f"--size: {e} (leave it out for the clips' native size)") from None
    if min_frames < 1:
        raise ValueError(f"--min-frames must be >= 1, got {min_frames}")
    clips = find_clips(videos, index, task, min_frames, allow_outside)
    if size is not None:
        small = [c for c in clips if min(c.height, c.width) < size]
        if small:
            worst = min(small, key=lambda c: min(c.height, c.width))
            log.warning("--size %d upscales %d clip(s) (%s is %dx%d: %.1fx more pixels); the frames gain no detail",
                        size, len(small), worst.path.name, worst.width, worst.height,
                        size * size / (min(worst.height, worst.width) ** 2))
    shapes = {(size, size) if size else (c.height, c.width) for c in clips}
    if len(shapes) != 1:
        raise ValueError(f"clips have different sizes {sorted(shapes)}: pass --size to make them square")
    (h, w), fps = shapes.pop(), round(clips[0].fps)
    plan = {"platform": "video", "videos": str(Path(videos).resolve()), "index": str(index) if index else None,
            "task": task, "camera": camera, "size": size, "kind": kind, "vcodec": vcodec}
    inputs = (Path(videos), *((Path(index),) if index else ()), *(c.path for c in clips))
    writer = StagedDatasetWriter(out, plan, overwrite=overwrite, resumable=False, inputs=inputs)
    try:
        return _write_clips(writer, clips, out, camera, size, kind, task, h, w, fps, vcodec, Path(videos), tqdm,
                            LeRobotAppender)
    except BaseException:
        writer.abort()  # nothing to resume from: no half-written staging area is left behind
        raise


def _write_clips(writer, clips, out, camera, size, kind, task, h, w, fps, vcodec, videos, tqdm, appender_cls):
    features = {C.image_key(camera): {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}}
    appender = appender_cls(writer.dataset_dir, f"stdr/{Path(out).name}", fps, features, "unknown", vcodec)
    try:
        for clip in tqdm(clips, desc="clips", unit="clip"):
            for img in decode(clip.path, size):
                appender.dataset.add_frame({C.image_key(camera): img, "task": clip.instruction})
            appender.dataset.save_episode()
    finally:
        # also on failure: LeRobot's writers flush when collected, which would re-create the
        # staging area the caller is about to remove
        appender.finalize()
    # provenance: each clip as the index gave it (relative to --videos, or absolute when allowed outside)
    given = [str(c.path.relative_to(videos)) if c.path.is_relative_to(videos) else str(c.path) for c in clips]

    def finish(root: Path, records: dict) -> None:
        cols = {C.EPISODE_KIND: {}, C.EPISODE_SUCCESS: {}, C.EPISODE_SEED: {}, C.EPISODE_RETRIES: {}, "stdr/source": {}}
        for i, _ in enumerate(clips):
            cols[C.EPISODE_KIND][i] = kind
            cols[C.EPISODE_SUCCESS][i] = kind == "expert"
            cols[C.EPISODE_SEED][i] = -1
            cols[C.EPISODE_RETRIES][i] = 0
            cols["stdr/source"][i] = given[i]
        write_episode_columns(root, cols)
        write_json_atomic(root / "meta" / C.STDR_META_FILE, {
            "platform": "video", "task": Path(out).name, "instruction": clips[0].instruction if task else None,
            "cameras": [camera], "image_size": [h, w], "fps": fps, "robot_type": "unknown",
            "clips": [{"file": g, "instruction": c.instruction, "frames": c.frames} for g, c in zip(given, clips,
                                                                                                strict=True)],
        })

    return writer.publish({}, finish)
