"""Write an annotator's labels into a dataset, atomically, through LeRobot's dataset tools.

Per frame: `stage_index` (and `grasp`, copied from `truth.grasp` where a simulator made the data) via
`lerobot.datasets.dataset_tools.modify_features`, which writes an edited copy. Per episode: the
SARM-compatible `sparse_subtask_*` columns (and LeRobot's legacy `subtask_*`), the annotation again
under its own name (`<name>_subtask_*`, so several annotations can be kept and compared), and
`stdr/annotator`. Per dataset: `meta/stdr.json` records the annotator, model and prompt version,
and `meta/temporal_proportions_sparse.json` the new stage priors. The copy replaces the original
only once it is complete; every episode gets labels or none does.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stdr_data import contract as C
from stdr_data.episode_columns import read_episode_table, write_episode_columns
from stdr_data.segments import check_monotone_labels, label_columns, temporal_proportions
from stdr_data.writer import write_json_atomic


def frame_table(root: Path, columns: list[str]):
    """Per-frame columns of the whole dataset (no video decoding), ordered by global index."""
    import pandas as pd

    files = sorted((Path(root) / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data files under data/ (not a LeRobot v3 dataset?)")
    df = pd.concat([pd.read_parquet(f, columns=["index", "episode_index", "frame_index", *columns]) for f in files])
    return df.sort_values("index").reset_index(drop=True)


def write_labels(root: Path, labels: dict[int, np.ndarray], *, name: str, stage_names: list[str],
                 info: dict, grasp: dict[int, np.ndarray] | None = None) -> Path:
    """Make `labels` (episode -> per-frame stage index) the dataset's active labels. `grasp`
    (episode -> per-frame bool, e.g. from the gripper) becomes the `grasp` column; without it,
    `truth.grasp` is copied where a simulator made the data."""
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).resolve()
    if not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"annotation name {name!r} must be letters, digits, '-' or '_'")
    table = read_episode_table(root)
    frames = frame_table(root, [C.TRUTH_GRASP] if has_feature(root, C.TRUTH_GRASP) else [])
    k = len(stage_names)
    missing = sorted(set(table.index) - set(labels))
    if missing:
        raise ValueError(f"{root}: no labels for episode(s) {missing[:10]}; nothing was written")
    stage = np.empty(len(frames), dtype=np.int64)
    for ep, lab in labels.items():
        rows = np.flatnonzero(frames["episode_index"].to_numpy() == ep)
        lab = np.asarray(lab, dtype=np.int64)
        if len(rows) != len(lab):
            raise ValueError(f"{root}: episode {ep} has {len(rows)} frames but {len(lab)} labels")
        check_monotone_labels(lab, k, where=f"{root} episode {ep}")
        stage[rows[np.argsort(frames['frame_index'].to_numpy()[rows])]] = lab

    src = LeRobotDataset(f"local/{root.name}", root=root)
    add = {C.STAGE: (stage.reshape(-1, 1), {"dtype": "int64", "shape": [1], "names": None})}
    if grasp is not None:
        held = np.zeros(len(frames), dtype=bool)
        for ep, g in grasp.items():
            rows = np.flatnonzero(frames["episode_index"].to_numpy() == ep)
            if len(rows) != len(g):
                raise ValueError(f"{root}: episode {ep} has {len(rows)} frames but {len(g)} grasp labels")
            held[rows[np.argsort(frames['frame_index'].to_numpy()[rows])]] = np.asarray(g, dtype=bool)
        add[C.GRASP] = (held.reshape(-1, 1), {"dtype": "bool", "shape": [1], "names": None})
        info = {**info, "grasp_source": info.get("grasp_labels", "annotator")}
    elif C.TRUTH_GRASP in frames.columns:
        held = np.stack(frames[C.TRUTH_GRASP].to_numpy()).reshape(-1, 1).astype(bool)
        add[C.GRASP] = (held, {"dtype": "bool", "shape": [1], "names": None})
        info = {**info, "grasp_source": C.TRUTH_GRASP}
    remove = [k_ for k_ in (C.STAGE, C.GRASP) if k_ in src.meta.features]
    staging = root.parent / f".{root.name}.annotating"
    stripped = root.parent / f".{root.name}.unlabelled"
    for d in (staging, stripped):
        if d.exists():
            shutil.rmtree(d)
    if remove:  # re-annotation: LeRobot refuses to add a feature that exists, so drop the old labels first
        src = modify_features(src, remove_features=remove, output_dir=stripped, repo_id=src.repo_id)
    modify_features(src, add_features=add, output_dir=staging, repo_id=src.repo_id)
    shutil.rmtree(stripped, ignore_errors=True)

    fps = float(src.meta.fps)
    columns: dict[str, dict[int, object]] = label_columns(
        {int(ep): labels[ep] for ep in table.index}, stage_names, fps, ("", C.SPARSE_PREFIX, f"{name}_"))
    columns[C.EPISODE_ANNOTATOR] = {int(ep): name for ep in table.index}
    write_episode_columns(staging, columns)

    meta_path = root / "meta" / C.STDR_META_FILE  # our metadata is not copied by LeRobot's tools
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    kinds = table[C.EPISODE_KIND] if C.EPISODE_KIND in table.columns else None
    experts = [labels[e] for e in table.index if kinds is None or kinds[e] == "expert"]
    props = temporal_proportions(experts, stage_names)
    info = {**info, "stage_names": stage_names, "num_stages": k}
    meta.setdefault("stage_names", stage_names)  # a task definition (simulators) stays as it is
    meta.setdefault("num_stages", k)
    meta |= {"active_labels": {"annotator": name, **info}, "temporal_proportions": props}
    meta.setdefault("annotations", {})[name] = info
    write_json_atomic(staging / "meta" / C.STDR_META_FILE, meta)
    write_json_atomic(staging / "meta" / C.SARM_PROPORTIONS_FILE, props)

    old = root.parent / f".{root.name}.old"
    if old.exists():
        shutil.rmtree(old)
    os.replace(root, old)
    os.replace(staging, root)
    shutil.rmtree(old, ignore_errors=True)
    return root


def has_feature(root: Path, feature: str) -> bool:
    info = json.loads((Path(root) / "meta" / "info.json").read_text())
    return feature in info["features"]


@dataclass(frozen=True)
class LabelChoice:
    """Which stage labels a `--labels` value means: what `named_labels` takes, their stage names and
    the source a model trained on them records."""

    name: str | None  # None: the active `stage_index` column; "truth"; or an annotation's name
    stage_names: list[str]
    source: str


def resolve_labels(root: Path, labels: str) -> LabelChoice:
    """The one meaning of `--labels`: "active" (the annotation made active last), "truth" (the
    simulator's) or the name of any annotation stored in the dataset. Labels and stage names always
    come from the same annotation."""
    root = Path(root)
    meta_path = root / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    annotations = meta.get("annotations", {})
    stored = f"; stored annotations: {', '.join(annotations)}" if annotations else ""
    if labels == "active":
        active = meta.get("active_labels", {})
        if "stage_names" not in active or not has_feature(root, C.STAGE):
            raise ValueError(f"--labels active: {root} has no active labels (no '{C.STAGE}' column): run "
                             f"`stdr-data annotate` first or pass --labels truth{stored}")
        return LabelChoice(None, list(active["stage_names"]), str(active["annotator"]))
    if labels == "truth":
        if "stage_names" not in meta or not has_feature(root, C.TRUTH_STAGE):
            raise ValueError(f"--labels truth: {root} has no simulator truth (no '{C.TRUTH_STAGE}' column or stage "
                             f"names; it was not made by a simulator): use --labels active after `stdr-data annotate`"
                             f"{stored}")
        return LabelChoice("truth", list(meta["stage_names"]), "truth")
    if labels in annotations:
        return LabelChoice(labels, list(annotations[labels]["stage_names"]),
                           str(annotations[labels].get("annotator", labels)))
    raise ValueError(f"--labels {labels!r}: {root} has no annotation of that name; expected active, truth"
                     f"{' or one of: ' + ', '.join(annotations) if annotations else ''}")


def named_labels(root: Path, name: str | None = None) -> dict[int, np.ndarray]:
    """Per-frame labels of the active annotation (the `stage_index` column) or of a named one
    (rebuilt from its `<name>_subtask_*` episode columns); `name="truth"` gives the simulator truth."""
    from stdr_data.segments import Segment, segments_to_labels

    root = Path(root)
    if name is None or name == "truth":
        column = C.STAGE if name is None else C.TRUTH_STAGE
        if not has_feature(root, column):
            raise ValueError(f"{root} has no active labels (no '{C.STAGE}' column): run stdr-data annotate first"
                             if name is None else
                             f"{root} has no '{C.TRUTH_STAGE}' column: it was not made by a simulator")
        df = frame_table(root, [column])
        return {int(ep): np.stack(g.sort_values("frame_index")[column].to_numpy()).reshape(-1)
                for ep, g in df.groupby("episode_index")}
    table = read_episode_table(root)
    cols = [f"{name}_subtask_names", f"{name}_subtask_start_frames", f"{name}_subtask_end_frames"]
    if not all(c in table.columns for c in cols):
        raise ValueError(f"{root} has no annotation named {name!r} (no {cols[0]} column)")
    meta = json.loads((root / "meta" / C.STDR_META_FILE).read_text())
    names = meta["annotations"][name]["stage_names"]
    out = {}
    for ep, row in table.iterrows():
        segs = [Segment(names.index(n), int(s), int(e)) for n, s, e in zip(*(row[c] for c in cols), strict=True)]
        out[int(ep)] = segments_to_labels(segs, int(row["length"]))
    return out
