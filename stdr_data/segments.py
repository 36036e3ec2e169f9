"""Stage labels as per-frame indices and as segments (start/end frames, inclusive), both ways.

Segments are what LeRobot's SARM tooling stores per episode; per-frame indices are what the
reward model trains on. Both must describe a monotone, gap-free cover of the episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    stage: int
    start: int  # first frame, inclusive
    end: int  # last frame, inclusive

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def check_monotone_labels(labels: np.ndarray, num_stages: int, where: str = "episode") -> None:
    """Raise ValueError unless labels are non-decreasing integers in [0, num_stages)."""
    labels = np.asarray(labels)
    if labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"{where}: expected a non-empty 1-D array of stage indices, got shape {labels.shape}")
    if labels.min() < 0 or labels.max() >= num_stages:
        raise ValueError(f"{where}: stage indices must lie in [0, {num_stages}), got {labels.min()}..{labels.max()}")
    if np.any(np.diff(labels) < 0):
        t = int(np.flatnonzero(np.diff(labels) < 0)[0]) + 1
        raise ValueError(f"{where}: stage labels go backwards at frame {t} ({labels[t - 1]} -> {labels[t]})")


def labels_to_segments(labels: np.ndarray) -> list[Segment]:
    """Run-length segments of a monotone label sequence (stages that never occur are absent)."""
    labels = np.asarray(labels)
    change = np.flatnonzero(np.diff(labels)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change - 1, [labels.size - 1]])
    return [Segment(int(labels[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def segments_to_labels(segments: list[Segment], length: int) -> np.ndarray:
    """Per-frame labels from segments that must tile [0, length) in order, without gaps or overlaps."""
    if not segments:
        raise ValueError("no segments")
    labels = np.empty(length, dtype=np.int64)
    expected = 0
    for seg in segments:
        if seg.start != expected or seg.end < seg.start:
            raise ValueError(f"segments must tile the episode in order; segment {seg} starts at {seg.start}, "
                             f"expected {expected}")
        labels[seg.start : seg.end + 1] = seg.stage
        expected = seg.end + 1
    if expected != length:
        raise ValueError(f"segments cover frames [0, {expected}) but the episode has {length} frames")
    return labels


def sarm_columns(labels: np.ndarray, stage_names: list[str], fps: float) -> dict[str, list]:
    """The five SARM subtask columns (names, start/end times, start/end frames) for one episode."""
    segs = labels_to_segments(labels)
    return {
        "subtask_names": [stage_names[s.stage] for s in segs],
        "subtask_start_times": [s.start / fps for s in segs],
        "subtask_end_times": [s.end / fps for s in segs],
        "subtask_start_frames": [s.start for s in segs],
        "subtask_end_frames": [s.end for s in segs],
    }


def label_columns(labels: dict[int, np.ndarray], stage_names: list[str], fps: float,
                  prefixes: tuple[str, ...]) -> dict[str, dict[int, list]]:
    """Episode columns (column -> episode -> value) holding each episode's segments under every prefix
    ("" = LeRobot's legacy SARM names, "sparse_" = SARM's, "truth_" / "<annotation>_" = ours)."""
    columns: dict[str, dict[int, list]] = {}
    for ep, lab in labels.items():
        for suffix, value in sarm_columns(lab, stage_names, fps).items():
            for prefix in prefixes:
                columns.setdefault(f"{prefix}{suffix}", {})[int(ep)] = value
    return columns


def temporal_proportions(episode_labels: list[np.ndarray], stage_names: list[str]) -> dict[str, float]:
    """Mean fraction of an episode spent in each stage (SARM's prior ᾱ_k), normalised to sum to 1."""
    k = len(stage_names)
    fractions = np.zeros(k)
    for labels in episode_labels:
        fractions += np.bincount(np.asarray(labels), minlength=k)[:k] / max(len(labels), 1)
    total = fractions.sum()
    if total > 0:
        fractions /= total
    return {name: float(f) for name, f in zip(stage_names, fractions, strict=True)}
