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
replaced unless asked, then only once its replacement is complete, and only if it is a dataset this
toolkit made (its `meta/stdr.json`) and not an input of the same command: `--overwrite` never
deletes a folder of someone's files.

One run at a time per output: `OutputLock` holds an exclusive `fcntl.flock` on `.<name>.lock` next
to the output for the life of the run and removes it at the end (the kernel drops the lock when the
process dies, so a lock file left by a killed run is simply taken over); a second run is refused
with the holder's PID.

Writing runs in a background process by default (`AppenderProcess`), overlapping LeRobot's
per-episode video encoding and statistics with the simulation of the next episode.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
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


class OutputInUseError(OutputExistsError):
    """Another live process holds the output's lock."""


class OutputLock:
    """An exclusive lock on `.<name>.lock` beside `path`, holding the owner's PID (flock: released
    by the kernel when the holder dies, so a stale lock file from a killed run is taken over)."""

    def __init__(self, path: Path, what: str = "conversion") -> None:
        import fcntl

        self._fd: int | None = None
        path = Path(path).resolve()
        self.file = path.parent / f".{path.name}.lock"
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise OutputInUseError(f"{path} is in use by PID {holder} (another {what} is writing it; "
                                       f"lock {self.file}): wait for it to finish") from None
            try:  # the holder we waited on may have removed the file meanwhile: lock the one on disk
                if os.stat(self.file).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Remove the lock file and drop the lock (a killed holder leaves the file: the next run takes it)."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.file)  # while still held, so no one can be holding the unlinked file
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def is_stdr_dataset(path: Path) -> bool:
    """A dataset this toolkit wrote (LeRobot's meta/info.json and our meta/stdr.json)."""
    return (Path(path) / "meta" / "info.json").is_file() and (Path(path) / "meta" / C.STDR_META_FILE).is_file()


def check_not_input(out: Path, inputs: list[Path], flag: str = "--out") -> None:
    """Refuse an output that is, or contains, an input of the same command."""
    out = Path(out).resolve()
    for src in inputs:
        src = Path(src).resolve()
        if src == out or out in src.parents:
            raise ValueError(f"{flag} {out} is {'an input' if src == out else 'a folder holding the input'} "
                             f"{src} of this command: choose another {flag}")


def check_replaceable(out: Path, marker: str = f"meta/{C.STDR_META_FILE}", what: str = "dataset") -> None:
    """`--overwrite` replaces only what this toolkit made (its `marker` file), never other files."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / marker).is_file():
        raise OutputExistsError(f"{out} exists and is not a {what} made by stdr (no {marker}): refusing to replace "
                                "it; remove it yourself or choose another output")


class StagedDatasetWriter:
    """Owns the staging area of one conversion: the plan, the episode journal, the atomic publish."""

    def __init__(self, out: Path, plan: dict, *, resume: bool = False, overwrite: bool = False,
                 resumable: bool = True, inputs: tuple[Path, ...] = ()) -> None:
        """`resumable=False`: the conversion keeps no journal, so a stale staging area is just removed.
        `inputs`: what the command reads (never replaced). The output's lock is held until `publish`
        or `close`."""
        if resume and overwrite:
            raise ValueError("--resume and --overwrite exclude each other")
        check_not_input(out, list(inputs))
        self.lock = OutputLock(out)
        try:
            self._open(Path(out), plan, resume=resume, overwrite=overwrite, resumable=resumable)
        except BaseException:
            self.lock.release()
            raise

    def close(self) -> None:
        """Release the output's lock (the staging area stays for --resume)."""
        self.lock.release()

    def __enter__(self) -> StagedDatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _open(self, out: Path, plan: dict, *, resume: bool, overwrite: bool, resumable: bool) -> None:
        self.out = Path(out).resolve()
        self.staging = self.out.parent / f".{self.out.name}.partial"
        self.journal_dir = self.staging / "episodes"
        self.dataset_dir = self.staging / "dataset"
        self.plan = {"format_version": FORMAT_VERSION, **plan}
        self.already_complete = False

        if self.out.exists() and not self.out.is_dir():
            raise OutputExistsError(f"{self.out} exists and is not a directory")
        if overwrite:
            check_replaceable(self.out)
        if resume and self.staging.exists():
            plan_file = self.staging / "plan.json"
            if not plan_file.exists():
                raise ValueError(f"cannot resume {self.staging}: it has no plan.json (its run stopped before "
                                 "recording anything); rerun with --overwrite to start over")
            old = read_json(plan_file)
            if diff := _plan_diff(old, self.plan):
                raise ValueError(f"cannot resume {self.staging}: it was started with other settings "
                                 f"({'; '.join(diff)}); rerun with those settings or use --overwrite")
        elif resume and self.out.exists() and any(self.out.iterdir()):
            meta = self.out / "meta" / C.STDR_META_FILE
            if not is_stdr_dataset(self.out):
                raise OutputExistsError(f"cannot resume into {self.out}: it is not a dataset made by stdr (no "
                                        f"meta/{C.STDR_META_FILE}) and no conversion is staged for it")
            old = read_json(meta).get("plan", {})
            if diff := _plan_diff(old, self.plan):
                raise OutputExistsError(f"{self.out} is a complete dataset made with other settings "
                                        f"({'; '.join(diff)}); use --overwrite to replace it")
            self.already_complete = True
            return
        elif self.staging.exists() and not overwrite and resumable:
            raise OutputExistsError(f"an interrupted conversion is staged at {self.staging}: pass --resume to "
                                    "continue it or --overwrite to start over")
        elif self.out.exists() and any(self.out.iterdir()) and not overwrite:
            if not is_stdr_dataset(self.out):
                raise OutputExistsError(f"{self.out} already exists and is not a dataset made by stdr: choose "
                                        "another output (it is never replaced)")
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
        self.close()
        return self.out

    def abort(self) -> None:
        """A conversion without a journal failed: drop its staging area, release the lock."""
        shutil.rmtree(self.staging, ignore_errors=True)
        self.close()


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


def _exit_with_parent(parent: int, interval: float = 0.5) -> None:
    """Exit this process as soon as `parent` is gone (kill -9 and the OOM killer leave no time to
    stop a worker, and a re-parented writer would keep its memory and the dataset's files)."""
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _worker_init(kwargs: dict, parent: int | None = None) -> None:
    """Runs in the writer process: one thread for torch/OpenMP, so the renderer keeps its core.
    Ctrl-C in a terminal reaches the whole process group: the parent handles it and stops this
    worker cleanly, so the worker itself ignores it. It exits when its parent dies."""
    global _APPENDER
    import signal

    if parent is not None:
        _exit_with_parent(parent)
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
                                             initializer=_worker_init, initargs=(appender_kwargs, os.getpid()))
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
