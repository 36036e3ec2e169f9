"""`stdr-data annotate`: run one annotator over a dataset and make its labels the active ones.

Expert episodes are annotated; random rollouts and failures get stage 0 on every frame (they have
no task structure to segment, and the reward model only uses them as out-of-distribution
negatives). Labels are written once every episode has them (apply.write_labels).
"""

from __future__ import annotations

import json
import logging
from argparse import Namespace
from pathlib import Path

import numpy as np

from stdr_data import contract as C
from stdr_data.annotate.apply import named_labels, write_labels
from stdr_data.episode_columns import read_episode_table

log = logging.getLogger(__name__)


def _meta(root: Path) -> dict:
    path = root / "meta" / C.STDR_META_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def _instruction(root: Path, episode_tasks) -> str:
    tasks = list(episode_tasks) if not isinstance(episode_tasks, str) else [episode_tasks]
    return tasks[0] if tasks else root.name


def make_backend(args: Namespace):
    from stdr_data.annotate.backends import OpenAIChatBackend, TransformersQwenVLBackend

    if args.backend == "http":
        return OpenAIChatBackend(args.vlm_url, args.model, api_key_env=args.api_key_env, timeout=args.timeout,
                                 retries=args.retries, backoff=args.backoff)
    return TransformersQwenVLBackend(args.model, device=args.device)


def sarm_labels(root: Path, table, experts: list[int]) -> tuple[dict[int, np.ndarray], list[str]]:
    """Per-frame labels from the subtask annotations LeRobot's SARM annotation tool writes, mapped
    frame by frame with LeRobot's own SARM lookup (`find_stage_and_tau`), so both sides agree."""
    from lerobot.rewards.sarm.sarm_utils import find_stage_and_tau

    prefix = "sparse_" if f"{C.SPARSE_PREFIX}subtask_names" in table.columns else ""
    cols = [f"{prefix}subtask_{c}" for c in ("names", "start_frames", "end_frames")]
    if cols[0] not in table.columns:
        raise ValueError(f"{root}: no SARM subtask annotations (episode columns sparse_subtask_names or "
                         "subtask_names); annotate with LeRobot's SARM annotation tool first")
    missing = [e for e in experts if not isinstance(table.loc[e, cols[0]], (list, np.ndarray))]
    if missing:
        raise ValueError(f"{root}: episodes {missing[:10]} have no {cols[0]} (every expert episode needs one)")
    props_path = root / "meta" / C.SARM_PROPORTIONS_FILE
    if props_path.exists():
        stage_names = list(json.loads(props_path.read_text()))
    else:  # names in order of first appearance
        stage_names = list(dict.fromkeys(n for e in experts for n in table.loc[e, cols[0]]))
    labels = {}
    for e in experts:
        names, starts, ends = (list(table.loc[e, c]) for c in cols)
        n = int(table.loc[e, "length"])
        labels[e] = np.array([find_stage_and_tau(t, n, names, starts, ends, stage_names, {})[0] for t in range(n)],
                             dtype=np.int64)
    return labels, stage_names


def check_args(args: Namespace) -> None:
    """Out-of-range values are errors, never read as "unset" (`--k 0` used to mean "the task's K")."""
    for flag in ("k", "frames", "reference", "max_tries", "concurrency", "max_frames"):
        value = getattr(args, flag, None)
        if value is not None and value < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    for flag in ("timeout",):
        value = getattr(args, flag, None)
        if value is not None and not value > 0:
            raise ValueError(f"--{flag} must be > 0, got {value}")


def annotate_dataset(args: Namespace) -> dict:
    """Annotate `args.dataset` in place, holding its lock (one writer at a time: another annotation
    or a conversion to the same folder is refused with its PID)."""
    from stdr_data.writer import OutputLock

    check_args(args)
    root = Path(args.dataset)
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    with OutputLock(root, what="annotation or conversion"):
        return _annotate(args, root)


def _annotate(args: Namespace, root: Path) -> dict:
    table = read_episode_table(root)
    meta = _meta(root)
    kinds = table[C.EPISODE_KIND] if C.EPISODE_KIND in table.columns else None
    experts = [int(e) for e in table.index if kinds is None or kinds[e] == "expert"]
    name = args.name or args.annotator
    report: dict = {"dataset": str(root), "annotator": args.annotator, "name": name, "experts": len(experts)}

    if args.annotator == "oracle":
        truth = named_labels(root, "truth")
        labels = {e: truth[e] for e in experts}
        k = int(max(lab.max() for lab in truth.values())) + 1
        stage_names = meta.get("stage_names") or [f"stage_{i + 1}" for i in range(k)]
        info = {"annotator": "oracle", "source": C.TRUTH_STAGE}
    elif args.annotator == "sarm":
        labels, stage_names = sarm_labels(root, table, experts)
        info = {"annotator": "sarm", "source": "episode columns sparse_subtask_* (or legacy subtask_*)"}
    elif args.annotator == "changepoint":
        from stdr_data.annotate.frames import DatasetFrames
        from stdr_data.annotate.offline import ChangePointAnnotator

        k = args.k or meta.get("num_stages")
        if not k:
            raise ValueError(f"{root}: the dataset has no task definition to take K from; pass --k")
        frames = DatasetFrames(root, args.camera)
        ann = ChangePointAnnotator(int(k), encoder=args.encoder, max_frames=args.max_frames)
        from tqdm import tqdm

        labels = {e: ann.segment(frames, e) for e in tqdm(experts, desc="changepoint", unit="ep")}
        stage_names = [f"stage_{i + 1}" for i in range(int(k))]
        info = {**ann.info(), "camera": frames.camera}
    else:
        from stdr_data.annotate.frames import DatasetFrames
        from stdr_data.annotate.vlm import EpisodeRequest, ResponseCache, VLMAnnotator, VLMSettings, default_cache_dir

        frames = DatasetFrames(root, args.camera)
        settings = VLMSettings(frames=args.frames, k=args.k, reference=args.reference, max_tries=args.max_tries,
                               concurrency=args.concurrency)
        backend = make_backend(args)
        try:
            no_cache, refresh = getattr(args, "no_cache", False), getattr(args, "refresh_cache", False)
            cache = ResponseCache(None if no_cache else args.cache_dir or default_cache_dir(), read=not refresh)
            ann = VLMAnnotator(backend, settings, cache)
            requests = [EpisodeRequest(e, frames.length(e), _instruction(root, table.loc[e, "tasks"]),
                                       lambda idx, e=e: frames.fetch(e, idx)) for e in experts]
            labels, vlm_report = ann.annotate(requests)
        finally:
            backend.close()
        report |= vlm_report
        stage_names = [f"stage_{i + 1}" for i in range(vlm_report["k"])]
        info = {**ann.info(), "camera": frames.camera, "k": vlm_report["k"],
                "reference_counts": vlm_report["reference_counts"], "reconciled": vlm_report["reconciled"]}

    for e in table.index:  # negatives: stage 0 throughout
        labels.setdefault(int(e), np.zeros(int(table.loc[e, "length"]), dtype=np.int64))
    write_labels(root, labels, name=name, stage_names=stage_names, info=info)
    report |= {"k": len(stage_names), "stage_names": stage_names}
    return report
