"""A dataset's summary: episodes by kind, frames, fps, cameras, stages and their durations, expert retries."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stdr_data import contract as C
from stdr_data.episode_columns import read_episode_table


def _stage_durations(table, prefix: str, names: list[str], kinds: list[str],
                     stored_names: list[str] | None = None) -> dict[str, float] | None:
    """Mean frames per stage, counted by stage index: a segment named `stored_names[i]` (the
    annotation's own names, e.g. stage_1..stage_K) counts for the task's stage `names[i]`."""
    cols = C.subtask_columns(prefix)
    if not all(c in table.columns for c in cols):
        return None
    rows = table[table[C.EPISODE_KIND].isin(kinds)] if C.EPISODE_KIND in table.columns else table
    index = {n: i for i, n in enumerate(stored_names or names)}
    totals = {n: [] for n in names}
    for _, row in rows.iterrows():
        per_ep = dict.fromkeys(names, 0)
        for name, s, e in zip(row[cols[0]], row[cols[3]], row[cols[4]], strict=True):
            i = index.get(name)
            if i is not None and i < len(names):
                per_ep[names[i]] += int(e) - int(s) + 1
        for n, v in per_ep.items():
            totals[n].append(v)
    return {n: float(np.mean(v)) if v else 0.0 for n, v in totals.items()}


def dataset_summary(root: Path) -> dict[str, Any]:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    meta = LeRobotDatasetMetadata(repo_id=f"local/{root.name}", root=root)
    stdr_path = root / "meta" / C.STDR_META_FILE
    stdr = json.loads(stdr_path.read_text()) if stdr_path.exists() else {}
    table = read_episode_table(root)
    kinds = table[C.EPISODE_KIND].value_counts().to_dict() if C.EPISODE_KIND in table.columns else {}
    cameras = {C.camera_of(k): list(meta.features[k]["shape"][:2]) for k in meta.video_keys + meta.image_keys}
    names = stdr.get("stage_names", [])
    summary: dict[str, Any] = {
        "root": str(root),
        "codebase_version": meta.info.codebase_version if hasattr(meta.info, "codebase_version") else None,
        "task": stdr.get("task"),
        "instruction": stdr.get("instruction"),
        "platform": stdr.get("platform"),
        "robot_type": meta.robot_type,
        "episodes": int(meta.total_episodes),
        "episodes_by_kind": {k: int(v) for k, v in kinds.items()},
        "frames": int(meta.total_frames),
        "fps": meta.fps,
        "cameras": cameras,
        "stage_names": names,
        "num_stages": len(names) or None,
        "grasp_stage": stdr.get("grasp_stage"),
        "annotator": stdr.get("active_labels", {}).get("annotator"),
        "expert_attempts": stdr.get("expert_attempts"),
        "expert_retries": stdr.get("expert_retries"),
        "expert_success_rate": stdr.get("expert_success_rate"),
        "success_rate_by_kind": ({k: float(g.mean()) for k, g in table.groupby(C.EPISODE_KIND)[C.EPISODE_SUCCESS]}
                                 if {C.EPISODE_KIND, C.EPISODE_SUCCESS} <= set(table.columns) else {}),
    }
    if names and kinds.get("expert"):
        active_names = stdr.get("active_labels", {}).get("stage_names")
        shown = names if not active_names or len(active_names) == len(names) else active_names  # K differs: its own
        summary["mean_stage_frames_expert"] = _stage_durations(table, C.SPARSE_PREFIX, shown, ["expert"],
                                                               active_names)
        summary["mean_truth_stage_frames_expert"] = _stage_durations(table, C.TRUTH_PREFIX, names, ["expert"])
    return summary


def format_summary(s: dict[str, Any]) -> str:
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(s["episodes_by_kind"].items())) or "kinds not recorded"
    cams = ", ".join(f"{c} ({h}x{w})" for c, (h, w) in s["cameras"].items()) or "none"
    lines = [f"dataset   {s['root']}"]
    if s["task"]:
        said = f' - "{s["instruction"]}"' if s["instruction"] else ""
        lines.append(f"task      {s['task']}{said} ({s['platform']}, {s['robot_type']})")
    lines += [
        f"episodes  {s['episodes']} ({kinds})",
        f"frames    {s['frames']} at {s['fps']} fps",
        f"cameras   {cams}",
    ]
    if s["stage_names"]:
        grasp = s["stage_names"][s["grasp_stage"]] if s["grasp_stage"] is not None else "-"
        lines.append(f"stages    K={s['num_stages']}: {' -> '.join(s['stage_names'])} (grasp stage: {grasp}; "
                     f"active labels: {s['annotator']})")
        for key, label in (("mean_stage_frames_expert", "active"), ("mean_truth_stage_frames_expert", "truth")):
            if s.get(key):
                lines.append(f"  mean {label} stage length on experts (frames): "
                             + ", ".join(f"{n} {v:.1f}" for n, v in s[key].items()))
    policy = s.get("success_rate_by_kind", {}).get("policy")
    if policy is not None:
        lines.append(f"policy    {s['episodes_by_kind']['policy']} rollouts, success rate {policy:.3f}")
    if s["expert_attempts"]:
        n_exp = s["episodes_by_kind"].get("expert", 0)
        lines.append(f"experts   {n_exp} kept of {s['expert_attempts']} attempts: success rate "
                     f"{s['expert_success_rate']:.3f}, {s['expert_retries']} retried with a new seed")
    return "\n".join(lines)
