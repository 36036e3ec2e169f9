"""Convert the paper's MetaWorld benchmark (8 tasks x (30 experts + 5 random rollouts)) and write a
CSV summary per task: episodes, frames, wall time, expert retries and success rate, stage lengths.

    python -m recipes.convert_benchmark --out data/metaworld --summary results/convert_metaworld.csv

Each task goes to `<out>/<task>`; a task whose dataset is already complete is skipped (`--resume`),
an interrupted one continues where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import time
from dataclasses import dataclass, field
from pathlib import Path

from stdr_data.convert import convert_metaworld
from stdr_data.info import dataset_summary
from stdr_data.sources.metaworld import MetaWorldConfig
from stdr_data.stages.metaworld import BENCHMARK_TASKS


@dataclass
class Args:
    out: Path = Path("data/metaworld")  # one dataset per task below this folder
    summary: Path = Path("results/convert_metaworld.csv")
    tasks: list[str] = field(default_factory=lambda: list(BENCHMARK_TASKS))
    episodes: int = 30
    negatives: int = 5
    size: int = 128
    camera: str = "corner"
    seed: int = 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Args.out)
    p.add_argument("--summary", type=Path, default=Args.summary)
    p.add_argument("--tasks", nargs="+", default=list(BENCHMARK_TASKS))
    for name in ("episodes", "negatives", "size", "seed"):
        p.add_argument(f"--{name}", type=int, default=getattr(Args, name))
    p.add_argument("--camera", default=Args.camera)
    args = Args(**vars(p.parse_args()))

    rows = []
    for task in args.tasks:
        existed = (args.out / task).exists()
        t0 = time.perf_counter()
        root = convert_metaworld(MetaWorldConfig(task, cameras=(args.camera,), size=args.size),
                                 args.out / task, episodes=args.episodes, negatives=args.negatives,
                                 seed=args.seed, resume=True)
        seconds = time.perf_counter() - t0
        s = dataset_summary(root)
        stages = s["mean_truth_stage_frames_expert"] or {}
        rows.append({
            "task": task, "episodes": s["episodes"], "experts": s["episodes_by_kind"].get("expert", 0),
            "negatives": s["episodes_by_kind"].get("random", 0), "frames": s["frames"],
            "wall_seconds": "" if existed else round(seconds, 1),  # blank: converted by an earlier run
            "expert_attempts": s["expert_attempts"],
            "expert_retries": s["expert_retries"], "expert_success_rate": round(s["expert_success_rate"], 3),
            "K": s["num_stages"],
            "mean_stage_frames": "; ".join(f"{n} {v:.1f}" for n, v in stages.items()),
        })
        print(rows[-1])
    args.summary.parent.mkdir(parents=True, exist_ok=True)
    with open(args.summary, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.summary}")


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
