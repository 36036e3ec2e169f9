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


def task_stage_names(meta: dict, k: int) -> list[str]:
    """The task's stage names when the annotation has the task's K (stage i is the task's stage i:
    labels are monotone from stage 0), else stage_1..stage_K."""
    names = meta.get("stage_names") or []
    return list(names) if len(names) == k else [f"stage_{i + 1}" for i in range(k)]


def _encoder_device(args: Namespace) -> str:
    """The frame encoder's device: CUDA when present unless --device names another."""
    import torch

    device = getattr(args, "device", "auto") or "auto"
    return ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device


def _state_key(root: Path, args: Namespace) -> str | None:
    from stdr_data.annotate.apply import has_feature

    key = getattr(args, "state_key", None) or C.STATE
    return key if has_feature(root, key) else None


def proprio_labels(root: Path, args: Namespace, meta: dict, table, experts: list[int]):
    """(labels of the experts, grasp labels of every episode, info) from the gripper and arm signals
    (`visual+proprio`: joined with the frame embeddings)."""
    from tqdm import tqdm

    from stdr_data.annotate.apply import frame_table, has_feature
    from stdr_data.annotate.proprio import ProprioAnnotator, VisualFeatures, grasp_labels, layout_for, signals

    k = args.k or meta.get("num_stages")
    if not k:
        raise ValueError(f"{root}: the dataset has no task definition to take K from; pass --k")
    layout = layout_for(meta.get("platform"), state_key=getattr(args, "state_key", None),
                        gripper_index=getattr(args, "gripper_index", None))
    cols = [layout.state_key] + ([C.ACTION] if has_feature(root, C.ACTION) else [])
    df = frame_table(root, cols)
    visual = None
    if args.annotator == "visual+proprio":
        from stdr_data.annotate.frames import DatasetFrames

        visual = VisualFeatures(DatasetFrames(root, args.camera), encoder=args.encoder, max_frames=args.max_frames,
                                device=_encoder_device(args))
    ann = ProprioAnnotator(int(k), layout, visual=visual)
    labels: dict[int, np.ndarray] = {}
    grasp: dict[int, np.ndarray] = {}
    grasp_starts: list[int] = []
    for ep, g in tqdm(df.groupby("episode_index"), desc=args.annotator, unit="ep"):
        ep = int(ep)
        g = g.sort_values("frame_index")
        state = np.stack(g[layout.state_key].to_numpy())
        action = np.stack(g[C.ACTION].to_numpy()) if C.ACTION in g.columns else None
        if ep in experts:
            labels[ep], details = ann.segment(ep, state, action)
            held = details["grasp"]
            sig = signals(state, action, layout)
            closing = sig.closing
            close = [t for t in details["events"] if closing is not None and closing[t] > 0.5]
            if close:  # the stage the first close event starts (the grasp stage when K agrees)
                grasp_starts.append(int(labels[ep][close[0]]))
        else:
            held = grasp_labels(signals(state, action, layout))
        if held is not None:
            grasp[ep] = held
    info = {**ann.info()}
    if visual is not None:
        info["camera"] = visual.frames.camera
    if len(grasp) == len(table.index):
        info["grasp_labels"] = f"gripper ({layout.state_key}[{layout.gripper_index}] / action command)"
        if grasp_starts:
            values, counts = np.unique(grasp_starts, return_counts=True)
            stage = int(values[np.argmax(counts)])
            if stage < int(k) - 1:  # a grasp stage needs a successor it guards
                info["grasp_stage"] = stage
    return labels, (grasp if len(grasp) == len(table.index) else None), info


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
    name = args.name or args.annotator.replace("+", "_")  # visual+proprio is kept as visual_proprio
    report: dict = {"dataset": str(root), "annotator": args.annotator, "name": name, "experts": len(experts)}
    grasp: dict[int, np.ndarray] | None = None  # grasp labels from the gripper (else truth.grasp is copied)

    if args.annotator == "oracle":
        truth = named_labels(root, "truth")
        labels = {e: truth[e] for e in experts}
        k = int(max(lab.max() for lab in truth.values())) + 1
        stage_names = meta.get("stage_names") or [f"stage_{i + 1}" for i in range(k)]
        info = {"annotator": "oracle", "source": C.TRUTH_STAGE}
    elif args.annotator == "sarm":
        labels, stage_names = sarm_labels(root, table, experts)
        info = {"annotator": "sarm", "source": "episode columns sparse_subtask_* (or legacy subtask_*)"}
    elif args.annotator in ("proprio", "visual+proprio") and _state_key(root, args) is not None:
        labels, grasp, info = proprio_labels(root, args, meta, table, experts)
        stage_names = task_stage_names(meta, info["k"])
        if info.get("grasp_stage") is not None:
            report["grasp_stage"] = info["grasp_stage"]
    elif args.annotator in ("changepoint", "proprio", "visual+proprio"):
        from stdr_data.annotate.frames import DatasetFrames
        from stdr_data.annotate.offline import ChangePointAnnotator, cached_embeddings

        if args.annotator != "changepoint":
            key = getattr(args, "state_key", None) or C.STATE
            note = (f"{root} has no '{key}' column: the {args.annotator} annotator fell back to the visual "
                    "change-point annotator (pass --state-key for a dataset that names its state otherwise)")
            log.warning(note)
            print(f"note: {note}")
            report["note"] = note
        k = args.k or meta.get("num_stages")
        if not k:
            raise ValueError(f"{root}: the dataset has no task definition to take K from; pass --k")
        frames = DatasetFrames(root, args.camera)
        ann = ChangePointAnnotator(int(k), encoder=args.encoder, max_frames=args.max_frames,
                                   embeddings=cached_embeddings(frames, args.encoder, _encoder_device(args)))
        from tqdm import tqdm

        labels = {e: ann.segment(frames, e) for e in tqdm(experts, desc="changepoint", unit="ep")}
        stage_names = task_stage_names(meta, int(k))
        info = {**ann.info(), "camera": frames.camera}
        if args.annotator != "changepoint":
            info |= {"requested": args.annotator, "fallback": "changepoint (no state)"}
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
        # the VLM's own stage numbering (train_reward maps it onto the task's stages by index when K agrees)
        stage_names = [f"stage_{i + 1}" for i in range(vlm_report["k"])]
        info = {**ann.info(), "camera": frames.camera, "k": vlm_report["k"],
                "reference_counts": vlm_report["reference_counts"], "reconciled": vlm_report["reconciled"]}

    for e in table.index:  # negatives: stage 0 throughout
        labels.setdefault(int(e), np.zeros(int(table.loc[e, "length"]), dtype=np.int64))
    write_labels(root, labels, name=name, stage_names=stage_names, info=info, grasp=grasp)
    report |= {"k": len(stage_names), "stage_names": stage_names}
    return report
