"""Parse and validate a VLM's segmentation answer: `[{"stage_number", "start_frame", "end_frame"}]`.

An answer is accepted only if it is well-formed JSON (prose around it is tolerated when the JSON
inside is valid), its stages are numbered consecutively, and its segments tile the whole episode
in order: the first starts at frame 0, the last ends at the last frame, none overlaps, and a stage
starts right after the previous one ends. Because the model only sees sampled frames, a "gap" that
contains no sampled frame is not a gap (the model named the next frame it saw); the boundary is then
put at the start the model gave.
"""

from __future__ import annotations

import json
import re

import numpy as np

from stdr_data.segments import Segment, segments_to_labels


class AnswerError(ValueError):
    """The answer is ill-formed; the message says why (it is logged with the re-query)."""


_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL)


def extract_json_array(text: str) -> list:
    """The JSON array in `text`: the whole text, a fenced block, or the outermost [...] span."""
    if not text or not text.strip():
        raise AnswerError("empty answer")
    candidates = [text.strip()]
    candidates += [m.strip() for m in _FENCE.findall(text)]
    first, last = text.find("["), text.rfind("]")
    if 0 <= first < last:
        candidates.append(text[first : last + 1])
    for c in candidates:
        try:
            value = json.loads(c)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            for key in ("segments", "stages"):
                if isinstance(value.get(key), list):
                    value = value[key]
                    break
        if isinstance(value, list):
            return value
    raise AnswerError("no valid JSON array of segments in the answer")


def _as_int(item: dict, key: str, i: int) -> int:
    if key not in item:
        raise AnswerError(f"segment {i} has no {key!r}")
    v = item[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise AnswerError(f"segment {i}: {key} = {v!r} is not an integer")
    try:
        f = float(v)
    except ValueError:
        raise AnswerError(f"segment {i}: {key} = {v!r} is not an integer") from None
    if not f.is_integer():
        raise AnswerError(f"segment {i}: {key} = {v!r} is not an integer")
    return int(f)


def parse_segments(text: str, num_frames: int, sampled: list[int] | np.ndarray,
                   expected_k: int | None = None) -> list[Segment]:
    """Validated segments (0-based stages) covering frames [0, num_frames) of the episode."""
    items = extract_json_array(text)
    if not items:
        raise AnswerError("the answer lists no segments")
    if not all(isinstance(it, dict) for it in items):
        raise AnswerError("every segment must be a JSON object")
    raw = [(_as_int(it, "stage_number", i), _as_int(it, "start_frame", i), _as_int(it, "end_frame", i))
           for i, it in enumerate(items)]
    numbers = [n for n, _, _ in raw]
    base = numbers[0]
    if base not in (0, 1) or numbers != list(range(base, base + len(numbers))):
        raise AnswerError(f"stage numbers must be consecutive from 1, got {numbers}")
    if expected_k is not None and len(raw) != expected_k:
        raise AnswerError(f"wrong number of stages: expected {expected_k}, got {len(raw)}")
    last = num_frames - 1
    sampled = np.asarray(sorted(sampled))
    for n, s, e in raw:
        if not (0 <= s <= last and 0 <= e <= last):
            raise AnswerError(f"stage {n} spans frames {s}..{e}, outside the episode's 0..{last}")
        if e < s:
            raise AnswerError(f"stage {n} ends (frame {e}) before it starts (frame {s})")
    if raw[0][1] != 0:
        raise AnswerError(f"the first stage must start at frame 0, not {raw[0][1]}")
    if raw[-1][2] != last:
        raise AnswerError(f"the last stage must end at the last frame ({last}), not {raw[-1][2]}")
    for (n0, _, e0), (n1, s1, _) in zip(raw, raw[1:], strict=False):
        if s1 <= e0:
            raise AnswerError(f"stages {n0} and {n1} overlap (frame {s1} <= {e0}): boundaries not monotone")
        if s1 > e0 + 1 and np.any((sampled > e0) & (sampled < s1)):
            raise AnswerError(f"gap between stage {n0} (ends {e0}) and stage {n1} (starts {s1}) "
                              "contains frames the model was shown")
    starts = [s for _, s, _ in raw]
    ends = [s - 1 for s in starts[1:]] + [last]
    segs = [Segment(k, s, e) for k, (s, e) in enumerate(zip(starts, ends, strict=True))]
    segments_to_labels(segs, num_frames)  # invariant check: a monotone, gap-free tiling
    return segs


def reconcile_k(segments: list[Segment], k: int) -> list[Segment]:
    """Force a segmentation to K stages: merge the shortest adjacent pair while there are too many,
    split the longest segment at its middle while there are too few (segments of >= 2 frames)."""
    bounds = [(s.start, s.end) for s in segments]
    while len(bounds) > k:
        i = min(range(len(bounds) - 1), key=lambda j: bounds[j][1] - bounds[j][0] + bounds[j + 1][1]
                - bounds[j + 1][0])
        bounds[i : i + 2] = [(bounds[i][0], bounds[i + 1][1])]
    while len(bounds) < k:
        i = max(range(len(bounds)), key=lambda j: bounds[j][1] - bounds[j][0])
        s, e = bounds[i]
        if e <= s:
            raise AnswerError(f"cannot split into {k} stages: the episode is too short")
        mid = (s + e + 1) // 2
        bounds[i : i + 1] = [(s, mid - 1), (mid, e)]
    return [Segment(j, s, e) for j, (s, e) in enumerate(bounds)]
