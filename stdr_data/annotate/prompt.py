"""The segmentation prompt (paper §III-B): task, frames with their original indices, JSON only."""

from __future__ import annotations

import base64
import io

import numpy as np

PROMPT_VERSION = "stdr-seg-v1"

SYSTEM = ("You are an expert in robot manipulation. You split videos of a robot doing a task into its "
          "functional stages (for example: reach, grasp, move, place). You answer with JSON only.")


def _jpeg_data_url(image: np.ndarray, quality: int = 90) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()


def instructions(task: str, num_frames: int, k: int | None) -> str:
    count = (f"Use exactly {k} stages." if k is not None
             else "Choose the number of stages the task logically has (usually 2 to 6).")
    return (
        f"Task: {task}\n"
        f"The video has {num_frames} frames, numbered 0 to {num_frames - 1}; the images above are samples, "
        "each labelled with its frame number.\n"
        f"Split the whole video into consecutive stages. {count} "
        "Stage numbers start at 1 and increase by one. The first stage starts at frame 0, the last ends at "
        f"frame {num_frames - 1}, and each stage starts at the frame right after the previous one ends. "
        "Use the frame numbers given above.\n"
        'Answer with JSON only, no prose: [{"stage_number": 1, "start_frame": 0, "end_frame": ...}, ...]'
    )


def build_messages(task: str, frames: list[np.ndarray], indices: list[int], num_frames: int,
                   k: int | None) -> list[dict]:
    """OpenAI chat-completions messages with the images inline (data URLs)."""
    content: list[dict] = []
    for idx, img in zip(indices, frames, strict=True):
        content.append({"type": "text", "text": f"Frame {idx}:"})
        content.append({"type": "image_url", "image_url": {"url": _jpeg_data_url(img)}})
    content.append({"type": "text", "text": instructions(task, num_frames, k)})
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}]


def sample_indices(num_frames: int, n: int) -> list[int]:
    """N frame indices spread uniformly over the episode, first and last included."""
    if num_frames < 2:
        raise ValueError(f"an episode of {num_frames} frame(s) cannot be segmented")
    if n < 2:
        raise ValueError(f"at least 2 frames must be sampled, asked for {n}")
    if n > num_frames:
        raise ValueError(f"asked for {n} frames but the episode has only {num_frames}")
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, n)})
