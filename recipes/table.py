"""The paper's Table I layout: best-checkpoint success (mean ± std over seeds), methods x tasks.

    python -m recipes.eval_policy runs/<task>/<reward>/seed<S>     # for every run (or --evaluate below)
    python -m recipes.table runs/ --out results/table1             # -> table1.md + table1.csv
    python -m recipes.table runs/ --evaluate --episodes 50         # evaluate runs that lack a result first
    python -m recipes.table runs/ --unavailable vip liv            # rows saying "weights not available here"

Reads every `policy_eval_<checkpoint>.json` under the runs folder (written by recipes.eval_policy).
Rows are methods (STDR, its ablations, Human-Dense, Sparse, VIP, LIV, DP when present), columns tasks.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recipes.plot_curves import LABELS, reward_sort_key


@dataclass
class Args:
    runs: Path = Path("runs")
    out: Path | None = None  # file stem; default: <runs>/table1
    checkpoint: str = "best"
    evaluate: bool = False  # run recipes.eval_policy on runs without a result
    episodes: int = 50
    unavailable: list[str] | None = None  # methods listed without numbers, e.g. vip liv where no official weights
    unavailable_reason: str = "weights not available here"


def gather(root: Path, checkpoint: str = "best") -> dict[tuple[str, str], list[float]]:
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    for path in sorted(Path(root).rglob(f"policy_eval_{checkpoint}.json")):
        r = json.loads(path.read_text())
        cells[(r["reward"], r["task"])].append(float(r["success_rate"]))
    return dict(cells)


def render(cells: dict[tuple[str, str], list[float]], unavailable: dict[str, str] | None = None
           ) -> tuple[str, list[dict]]:
    """Markdown table + CSV rows; `unavailable` methods get a row with their reason instead of numbers
    (random-initialised VIP/LIV would print meaningless figures)."""
    unavailable = unavailable or {}
    methods = sorted({m for m, _ in cells} | set(unavailable), key=reward_sort_key)
    tasks = sorted({t for _, t in cells})
    lines = ["| method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    rows = []
    for m in methods:
        if m in unavailable:
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join([unavailable[m]] * len(tasks)) + " |")
            continue
        cols = []
        for t in tasks:
            v = cells.get((m, t))
            cols.append(f"{np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)})" if v else "–")
            if v:
                rows.append({"method": m, "task": t, "mean": float(np.mean(v)), "std": float(np.std(v)),
                             "seeds": len(v)})
        lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n", rows


def main(argv=None) -> list[dict]:
    import sys

    from stdr_data.dataclass_cli import parse_dataclass

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--runs", *argv]
    args = parse_dataclass(Args, argv, __doc__)
    if args.evaluate:
        from recipes.eval_policy import evaluate_run
        from recipes.train_ppo import read_eval_csv

        for cfg in sorted(args.runs.rglob("config.json")):
            run = cfg.parent
            ckpt, result_path = run / f"{args.checkpoint}.zip", run / f"policy_eval_{args.checkpoint}.json"
            if not ckpt.exists():
                continue
            rows = read_eval_csv(run / "eval.csv")
            if not rows or rows[-1]["steps"] < json.loads(cfg.read_text())["total_steps"]:
                print(f"{run}: not finished, left out", flush=True)
                result_path.unlink(missing_ok=True)
                continue
            if result_path.exists():
                old = json.loads(result_path.read_text())
                if old["episodes"] == args.episodes and result_path.stat().st_mtime >= ckpt.stat().st_mtime:
                    continue  # up to date
            result = evaluate_run(run, args.checkpoint, args.episodes)
            result_path.write_text(json.dumps(result, indent=2) + "\n")
            print(f"{run}: success {result['success_rate']:.2f}", flush=True)
    cells = gather(args.runs, args.checkpoint)
    if not cells:
        raise SystemExit(f"{args.runs}: no policy_eval_{args.checkpoint}.json found (run recipes.eval_policy, "
                         "or pass --evaluate)")
    md, rows = render(cells, {m: args.unavailable_reason for m in args.unavailable or []})
    stem = args.out or args.runs / "table1"
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.md").write_text(md)
    with open(f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["method", "task", "mean", "std", "seeds"])
        w.writeheader()
        w.writerows(rows)
    print(md, end="")
    print(f"wrote {stem}.md and {stem}.csv")
    return rows


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
