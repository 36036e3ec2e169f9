"""Robust choice of a task's stage count K from the VLM's segment counts on reference demos."""

from __future__ import annotations

from collections import Counter

import numpy as np


def trimmed_mean(values: list[int], trim: float = 0.2) -> float:
    """Mean after dropping `trim` of the values at each end (at least the middle one is kept)."""
    x = np.sort(np.asarray(values, dtype=float))
    cut = int(len(x) * trim)
    if len(x) - 2 * cut < 1:
        cut = (len(x) - 1) // 2
    return float(x[cut : len(x) - cut].mean())


def robust_k(counts: list[int], trim: float = 0.2) -> int:
    """The mode of the counts; among tied modes, the one closest to the trimmed mean (then the smaller)."""
    if not counts:
        raise ValueError("no segment counts to choose K from")
    freq = Counter(counts)
    top = max(freq.values())
    modes = sorted(k for k, n in freq.items() if n == top)
    if len(modes) == 1:
        return modes[0]
    centre = trimmed_mean(counts, trim)
    return min(modes, key=lambda k: (abs(k - centre), k))
