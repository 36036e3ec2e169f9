"""Stage labels against simulator truth: frame accuracy, boundary error, K agreement.

Boundary error (frames): with the same number of stages, the mean |predicted - true| over the
boundaries paired in order; otherwise the mean distance from each true boundary to the nearest
predicted one. K agreement: the fraction of episodes whose number of segments matches the truth's.
Only expert episodes are scored (random rollouts carry no task structure).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stdr_data import contract as C
from stdr_data.annotate.apply import named_labels
from stdr_data.episode_columns import read_episode_table
from stdr_data.segments import labels_to_segments


def boundaries(labels: np.ndarray) -> np.ndarray:
    return np.array([s.start for s in labels_to_segments(labels)[1:]], dtype=float)


def episode_scores(pred: np.ndarray, true: np.ndarray) -> dict:
    if len(pred) != len(true):
        raise ValueError(f"{len(pred)} predicted labels for {len(true)} frames")
    bp, bt = boundaries(pred), boundaries(true)
    if len(bt) == 0:
        err = 0.0 if len(bp) == 0 else float("nan")
    elif len(bp) == len(bt):
        err = float(np.abs(bp - bt).mean())
    elif len(bp) == 0:
        err = float("nan")
    else:
        err = float(np.abs(bt[:, None] - bp[None, :]).min(axis=1).mean())
    return {"frame_accuracy": float(np.mean(pred == true)), "boundary_error": err,
            "k_pred": len(bp) + 1, "k_true": len(bt) + 1, "k_agree": len(bp) == len(bt)}


def _mean(values: list[float]) -> float | None:
    v = [x for x in values if x == x]  # drop NaN
    return float(np.mean(v)) if v else None


def evaluate_dataset(root: Path, annotation: str | None = None) -> dict:
    root = Path(root)
    truth = named_labels(root, "truth")
    pred = named_labels(root, annotation)
    table = read_episode_table(root)
    kinds = table[C.EPISODE_KIND] if C.EPISODE_KIND in table.columns else None
    experts = [int(e) for e in table.index if kinds is None or kinds[e] == "expert"]
    scores = {e: episode_scores(pred[e], truth[e]) for e in experts}
    meta_path = root / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return {
        "dataset": str(root), "task": meta.get("task", root.name),
        "annotation": annotation or meta.get("active_labels", {}).get("annotator"),
        "episodes": len(scores),
        "frame_accuracy": _mean([s["frame_accuracy"] for s in scores.values()]),
        "boundary_error_frames": _mean([s["boundary_error"] for s in scores.values()]),
        "k_agreement": _mean([float(s["k_agree"]) for s in scores.values()]),
        "per_episode": scores,
    }


def evaluate(roots: list[Path], annotation: str | None = None) -> dict:
    per_task = [evaluate_dataset(r, annotation) for r in roots]
    n = sum(t["episodes"] for t in per_task)

    def pooled(key: str) -> float | None:
        vals = [(t[key], t["episodes"]) for t in per_task if t[key] is not None]
        return sum(v * w for v, w in vals) / sum(w for _, w in vals) if vals else None

    return {"per_task": per_task, "overall": {"episodes": n, **{k: pooled(k) for k in
            ("frame_accuracy", "boundary_error_frames", "k_agreement")}}}


def format_report(report: dict) -> str:
    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    def row(task: str, annotation: str, r: dict) -> str:
        return (f"{task:24s} {annotation:12s} {r['episodes']:8d} {f(r['frame_accuracy'], '.3f'):>9s} "
                f"{f(r['boundary_error_frames'], '.1f'):>12s} {f(r['k_agreement'], '.2f'):>7s}")

    lines = [f"{'task':24s} {'annotation':12s} {'episodes':>8s} {'frame acc':>9s} {'boundary err':>12s} "
             f"{'K agree':>7s}"]
    lines += [row(t["task"], str(t["annotation"]), t) for t in report["per_task"]]
    lines.append(row("overall", "", report["overall"]))
    return "\n".join(lines)
