"""Per-episode columns in a LeRobot v3 dataset's episode metadata (meta/episodes/*.parquet).

LeRobot has no API for extra episode columns; its SARM annotation tool
(`lerobot.data_processing.sarm_annotations.subtask_annotation.save_annotations_to_dataset`) rewrites
the episode parquet files with pandas. We do the same, file by file, but atomically (write a
sibling file, then rename), so an interrupted write never leaves a half-written metadata file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pandas as pd


def episode_files(root: Path) -> list[Path]:
    files = sorted((Path(root) / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no episode metadata under meta/episodes/ (not a LeRobot v3 dataset?)")
    return files


def write_episode_columns(root: Path, columns: dict[str, dict[int, Any]]) -> None:
    """Set `columns[name][episode_index] = value` in the episode metadata (new columns are created).

    Every episode of the dataset must get a value for every column, so no episode is left with a
    partial set of labels.
    """
    files = episode_files(root)
    indices: list[int] = []
    for path in files:
        indices += pd.read_parquet(path, columns=["episode_index"])["episode_index"].tolist()
    for name, values in columns.items():
        missing = sorted(set(indices) - set(values))
        if missing:
            raise ValueError(f"{root}: column {name!r} has no value for episode(s) {missing[:10]}")
    for path in files:
        df = pd.read_parquet(path)
        for name, values in columns.items():
            df[name] = [values[int(i)] for i in df["episode_index"]]
        tmp = path.with_name(f".{path.name}.tmp")
        df.to_parquet(tmp, engine="pyarrow", compression="snappy", index=False)
        os.replace(tmp, path)


def read_episode_table(root: Path) -> pd.DataFrame:
    """All episode metadata rows (without the per-episode stats columns), indexed by episode_index."""
    frames = []
    for path in episode_files(root):
        df = pd.read_parquet(path)
        frames.append(df[[c for c in df.columns if not c.startswith("stats/")]])
    return pd.concat(frames).set_index("episode_index", drop=False).sort_index()
