"""Learning curves and a success table from a folder of PPO runs (recipes.train_ppo run folders).

    python -m recipes.plot_curves runs/                       # -> runs/curves.png, runs/summary.md, .csv
    python -m recipes.plot_curves runs/ --out results/ --metric eval_success_rate

Each run folder holds config.json (task, reward, seed) and eval.csv. Curves: success rate vs env
steps, mean ± std across seeds, one panel per task, one line per reward (the paper's Fig. 3 style).
Table: final (last evaluation) and best (max over evaluations) success per task and reward,
mean ± std over seeds. Learned rewards are told apart by their reward form and stage hysteresis
(`stdr:potential`, `stdr:paper:m3`; runs from before the forms count as `paper`).
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REWARD_ORDER = ("stdr", "stdr-stage-only", "stdr-progress-only", "stdr-no-grasp", "dense", "sparse", "vip", "liv",
                "dp")
LABELS = {"stdr": "STDR", "dense": "Human-Dense", "sparse": "Sparse", "stdr-stage-only": "Stage-Only",
          "stdr-progress-only": "Progress-Only", "stdr-no-grasp": "STDR w/o grasp gate", "vip": "VIP", "liv": "LIV",
          "dp": "Diffusion Policy"}


@dataclass
class Args:
    runs: Path = Path("runs")  # folder searched recursively for run folders (config.json + eval.csv)
    out: Path | None = None  # default: the runs folder
    metric: str = "eval_success_rate"
    finished_only: bool = False  # leave out runs still short of their total_steps (e.g. still training)


@dataclass
class Run:
    task: str
    reward: str
    seed: int
    steps: np.ndarray
    values: np.ndarray
    path: Path
    finished: bool


def find_runs(root: Path, metric: str = "eval_success_rate") -> list[Run]:
    runs = []
    for csv_path in sorted(Path(root).rglob("eval.csv")):
        cfg_path = csv_path.parent / "config.json"
        if not cfg_path.exists():
            raise FileNotFoundError(f"{csv_path.parent}: eval.csv without config.json (not a train_ppo run folder)")
        cfg = json.loads(cfg_path.read_text())
        with csv_path.open() as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        if metric not in rows[0]:
            raise KeyError(f"{csv_path}: no column {metric!r} (columns: {', '.join(rows[0])})")
        steps = np.array([float(r["steps"]) for r in rows])
        values = np.array([float(r[metric]) for r in rows])
        runs.append(Run(cfg["task"], run_reward(cfg), int(cfg["seed"]), steps, values, csv_path.parent,
                        bool(steps[-1] >= cfg["total_steps"])))
    return runs


def run_reward(cfg: dict) -> str:
    """The run's reward with its form for learned rewards: `stdr:capped`, `stdr:potential:m3`."""
    reward = cfg["reward"]
    if reward in ("sparse", "dense", "dp"):
        return reward
    key = f"{reward}:{cfg.get('reward_form') or 'paper'}"
    m = int(cfg.get("stage_hysteresis", 1) or 1)
    return f"{key}:m{m}" if m > 1 else key


def reward_label(reward: str) -> str:
    base, *rest = reward.split(":")
    return LABELS.get(base, base) + (f" ({', '.join(rest)})" if rest else "")


def group(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[(r.task, r.reward)].append(r)
    return dict(groups)


def mean_curve(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeds on a common step grid (the union of their evaluation steps, up to the shortest run)."""
    end = min(r.steps[-1] for r in runs)
    grid = np.unique(np.concatenate([r.steps[r.steps <= end] for r in runs]))
    ys = np.stack([np.interp(grid, r.steps, r.values) for r in runs])
    return grid, ys.mean(0), ys.std(0)


def reward_sort_key(reward: str) -> tuple[int, str]:
    base = reward.split(":")[0]
    return (REWARD_ORDER.index(base) if base in REWARD_ORDER else len(REWARD_ORDER), reward)


def summary_rows(groups: dict[tuple[str, str], list[Run]]) -> list[dict]:
    rows = []
    for (task, reward), runs in sorted(groups.items(), key=lambda kv: (kv[0][0], reward_sort_key(kv[0][1]))):
        final = np.array([r.values[-1] for r in runs])
        best = np.array([np.nanmax(r.values) for r in runs])
        rows.append({"task": task, "reward": reward, "seeds": len(runs), "steps": int(min(r.steps[-1] for r in runs)),
                     "final_mean": float(final.mean()), "final_std": float(final.std()),
                     "best_mean": float(best.mean()), "best_std": float(best.std())})
    return rows


def write_table(rows: list[dict], md_path: Path, csv_path: Path, metric: str = "eval_success_rate") -> None:
    name = "success" if metric == "eval_success_rate" else metric
    lines = [f"| task | reward | seeds | steps | final {name} | best {name} |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {reward_label(r['reward'])} | {r['seeds']} | {r['steps']} | "
                     f"{r['final_mean']:.2f} ± {r['final_std']:.2f} | {r['best_mean']:.2f} ± {r['best_std']:.2f} |")
    md_path.write_text("\n".join(lines) + "\n")
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def plot(groups: dict[tuple[str, str], list[Run]], path: Path, metric: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for t, _ in groups})
    cols = min(4, len(tasks))
    rows = (len(tasks) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        for reward in sorted({r for t, r in groups if t == task}, key=reward_sort_key):
            runs = groups[(task, reward)]
            x, m, s = mean_curve(runs)
            line, = ax.plot(x, m, label=f"{reward_label(reward)} (n={len(runs)})")
            ax.fill_between(x, np.clip(m - s, 0, None), m + s, color=line.get_color(), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(metric.replace("_", " "))
        if "success" in metric:
            ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    import sys

    from stdr_data.dataclass_cli import parse_dataclass

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and not argv[0].startswith("-"):  # the runs folder as a positional argument
        argv = ["--runs", *argv]
    args = parse_dataclass(Args, argv, __doc__)
    runs = find_runs(args.runs, args.metric)
    if args.finished_only:
        runs = [r for r in runs if r.finished]
    if not runs:
        raise SystemExit(f"{args.runs}: no run folders (config.json + eval.csv) found")
    out = args.out or args.runs
    out.mkdir(parents=True, exist_ok=True)
    groups = group(runs)
    rows = summary_rows(groups)
    plot(groups, out / "curves.png", args.metric)
    write_table(rows, out / "summary.md", out / "summary.csv", args.metric)
    print((out / "summary.md").read_text(), end="")
    print(f"curves: {out / 'curves.png'}\ntable: {out / 'summary.md'} (+ summary.csv)")
    return rows


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
