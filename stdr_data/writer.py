"""Atomic, resumable dataset writing.

A conversion is staged next to its output, in `.<name>.partial/`:

    plan.json                what was asked for (a resume must ask for the same)
    episodes/<name>.npz      the journal: every finished episode, written atomically (tmp + rename)
    episodes/<name>.json     its record (kind, seed, retries, truth segments, ...)
    dataset/                 the LeRobot dataset, appended episode by episode in plan order by one
                             writer (LeRobotDataset.create / add_frame / save_episode / finalize)

Only once `dataset/` is finalized and has its episode columns and metadata is it renamed to the
output path, so an interrupted run (Ctrl-C, crash) never leaves a dataset that loads as complete.
`--resume` keeps the journal, rebuilds `dataset/` from it (a LeRobot dataset that was not finalized
cannot be appended to) and simulates only the missing episodes. An existing output is never
replaced unless asked, and then only once its replacement is complete.

Writing runs in a background process by default (`AppenderProcess`), overlapping LeRobot's
per-episode video encoding and statistics with the simulation of the next episode.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stdr_data import contract as C
from stdr_data.sources.episode import Episode

FORMAT_VERSION = 1


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


def write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _plan_diff(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


class OutputExistsError(FileExistsError):
    pass


class StagedDatasetWriter:
    """Owns the staging area of one conversion: the plan, the episode journal, the atomic publish."""

    def __init__(self, out: Path, plan: dict, *, resume: bool = False, overwrite: bool = False,
                 resumable: bool = True) -> None:
        """`resumable=False`: the conversion keeps no journal, so a stale staging area is just removed."""
        if resume and overwrite:
            raise ValueError("--resume and --overwrite exclude each other")
        self.out = Path(out).resolve()
        self.staging = self.out.parent / f".{self.out.name}.partial"
        self.journal_dir = self.staging / "episodes"
        self.dataset_dir = self.staging / "dataset"
        self.plan = {"format_version": FORMAT_VERSION, **plan}
        self.already_complete = False

        if self.out.exists() and not self.out.is_dir():
            raise OutputExistsError(f"{self.out} exists and is not a directory")
        if resume and self.staging.exists():
            plan_file = self.staging / "plan.json"
            old = read_json(plan_file) if plan_file.exists() else {}
            if diff := _plan_diff(old, self.plan):
                raise ValueError(f"cannot resume {self.staging}: it was started with other settings "
                                 f"({'; '.join(diff)}); rerun with those settings or use --overwrite")
        elif resume and self.out.exists():
            meta = self.out / "meta" / C.STDR_META_FILE
            old = read_json(meta).get("plan", {}) if meta.exists() else {}
            if diff := _plan_diff(old, self.plan):
                raise OutputExistsError(f"{self.out} is a complete dataset made with other settings "
                                        f"({'; '.join(diff)}); use --overwrite to replace it")
            self.already_complete = True
            return
        elif self.staging.exists() and not overwrite and resumable:
            raise OutputExistsError(f"an interrupted conversion is staged at {self.staging}: pass --resume to "
                                    "continue it or --overwrite to start over")
        elif self.out.exists() and any(self.out.iterdir()) and not overwrite:
            raise OutputExistsError(f"{self.out} already exists: pass --overwrite to replace it (the old one is "
                                    "kept until the new one is complete) or --resume to continue a conversion")
        if not resume and self.staging.exists():
            shutil.rmtree(self.staging)
        if self.dataset_dir.exists():
            shutil.rmtree(self.dataset_dir)  # never finalized: rebuilt from the journal
        self.journal_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.staging / "plan.json", self.plan)

    # -- journal ------------------------------------------------------------------------------
    def completed(self) -> dict[str, dict]:
        """Records of the journaled episodes, by name (an episode counts once both files exist)."""
        return {
            p.stem: read_json(p)
            for p in sorted(self.journal_dir.glob("*.json"))
            if not p.name.startswith(".") and p.with_suffix(".npz").exists()
        }

    def journal(self, name: str, episode: Episode, record: dict) -> Path:
        path = self.journal_dir / f"{name}.npz"
        episode.save(path)
        write_json_atomic(path.with_suffix(".json"), record)  # written last: marks the episode done
        return path

    # -- publishing ---------------------------------------------------------------------------
    def publish(self, records: dict[str, dict], finish: Callable[[Path, dict[str, dict]], None]) -> Path:
        """Let `finish(dataset_dir, records)` add episode columns and metadata to the finalized
        dataset, then move it to the output path atomically and drop the staging area."""
        finish(self.dataset_dir, records)
        meta = self.dataset_dir / "meta" / C.STDR_META_FILE
        stdr_meta = read_json(meta) if meta.exists() else {}
        write_json_atomic(meta, {**stdr_meta, "plan": self.plan})

        old = self.out.parent / f".{self.out.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if self.out.exists():
            os.replace(self.out, old)
        os.replace(self.dataset_dir, self.out)
        shutil.rmtree(old, ignore_errors=True)
        shutil.rmtree(self.staging, ignore_errors=True)
        return self.out


class LeRobotAppender:
    """Appends journaled episodes to one LeRobot dataset through LeRobot's own writer API."""

    def __init__(self, root: Path, repo_id: str, fps: int, features: dict, robot_type: str,
                 vcodec: str | None = None) -> None:
        from lerobot.configs.video import RGBEncoderConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        encoder = RGBEncoderConfig(vcodec=vcodec) if vcodec else None
        self.dataset = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=root,
                                             robot_type=robot_type, use_videos=True, rgb_encoder=encoder,
                                             streaming_encoding=True)

    def append(self, path: Path, kind: str, seed: int, task: str) -> None:
        episode = Episode.load(path, kind=kind, seed=seed, task=task)
        for frame in episode.frames():
            self.dataset.add_frame(frame)
        self.dataset.save_episode()

    def finalize(self) -> None:
        self.dataset.finalize()


# One appender per worker process (the pool has a single worker, so tasks run in submit order).
_APPENDER: LeRobotAppender | None = None


def _worker_init(kwargs: dict) -> None:
    """Runs in the writer process: one thread for torch/OpenMP, so the renderer keeps its core.
    Ctrl-C in a terminal reaches the whole process group: the parent handles it and stops this
    worker cleanly, so the worker itself ignores it."""
    global _APPENDER
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner for every episode otherwise
    _APPENDER = LeRobotAppender(**kwargs)


def _worker_append(path: Path, kind: str, seed: int, task: str) -> None:
    assert _APPENDER is not None
    _APPENDER.append(path, kind, seed, task)


def _worker_finalize() -> None:
    assert _APPENDER is not None
    _APPENDER.finalize()


class AppenderProcess:
    """A `LeRobotAppender` in a background process, fed journal paths in order.

    Spawned, not forked: the parent holds a GL context a forked child must not inherit. Queued
    episodes are journal paths (the frames are on disk already), so the queue costs no memory and
    the simulation never waits for the writer; `finalize` waits for the backlog.
    With background=False everything runs inline.
    """

    def __init__(self, appender_kwargs: dict, *, background: bool = True, max_pending: int = 10_000) -> None:
        self.max_pending = max_pending
        self._pending: list = []
        self._pool = None
        self._inline: LeRobotAppender | None = None
        if background:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                                             initializer=_worker_init, initargs=(appender_kwargs,))
            self._pending.append(self._pool.submit(int))  # start the worker (imports LeRobot) right away
        else:
            self._inline = LeRobotAppender(**appender_kwargs)

    def append(self, path: Path, kind: str, seed: int, task: str) -> None:
        if self._inline is not None:
            self._inline.append(path, kind, seed, task)
            return
        while len(self._pending) >= self.max_pending:
            self._pending.pop(0).result()  # re-raises a writer error here
        self._pending.append(self._pool.submit(_worker_append, path, kind, seed, task))

    def finalize(self) -> None:
        if self._inline is not None:
            self._inline.finalize()
            return
        while self._pending:
            self._pending.pop(0).result()
        self._pool.submit(_worker_finalize).result()

    def __enter__(self) -> AppenderProcess:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if self._pool is not None:
            # On an error or Ctrl-C, drop queued work: the journal keeps every finished episode.
            self._pool.shutdown(wait=exc_type is None, cancel_futures=exc_type is not None)
