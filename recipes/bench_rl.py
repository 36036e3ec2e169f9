"""Env-steps/s of PPO with reward=dense vs reward=stdr on the same task, side by side in one run.

    python -m recipes.bench_rl --task button-press-v3 --reward-checkpoint checkpoints/button-press
    python -m recipes.bench_rl ... --render-size 96 --n-envs 4

Both runs use the same PPO settings and number of envs; the STDR run renders the camera in the env
workers and scores the frames in the main process. Throughput is measured inside training (from
recipes.train_ppo's eval.csv, evaluation switched off), so start-up is not counted. The goal: the
STDR run costs at most 2x the dense run's wall time per step, rendering included.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Args:
    task: str = "button-press-v3"
    reward_checkpoint: Path = Path("checkpoints/button-press")
    steps: int = 4096  # env steps per run (a multiple of n_envs * n_steps gives whole PPO iterations)
    n_envs: int = 2
    n_steps: int = 512
    render_size: int | None = None
    torch_threads: int = 1
    device: str = "auto"
    compare_encoding: bool = True  # also time STDR with the encoder in the main process


def throughput(run_dir: Path) -> float:
    from recipes.train_ppo import read_eval_csv

    rows = read_eval_csv(run_dir / "eval.csv")
    return rows[-1]["steps"] / rows[-1]["wall_time_s"]


def main(argv=None) -> dict:
    from recipes import train_ppo
    from stdr_data.dataclass_cli import parse_dataclass

    args = parse_dataclass(Args, argv, __doc__)
    results = {}
    runs = [("dense", []), ("stdr", ["--encode-in-workers"])]
    if args.compare_encoding:
        runs.append(("stdr", ["--no-encode-in-workers"]))
    with tempfile.TemporaryDirectory() as tmp:
        for i, (reward, extra) in enumerate(runs):
            flags = ["--task", args.task, "--reward", reward, "--total-steps", str(args.steps),
                     "--n-envs", str(args.n_envs), "--n-steps", str(args.n_steps), "--eval-every", str(args.steps),
                     "--eval-episodes", "0", "--horizon", "200", "--torch-threads", str(args.torch_threads),
                     "--device", args.device, "--out", f"{tmp}/{i}", "--no-progress", *extra]
            if reward == "stdr":
                flags += ["--reward-checkpoint", str(args.reward_checkpoint)]
                if args.render_size:
                    flags += ["--render-size", str(args.render_size)]
            name = reward if not extra else f"{reward} ({extra[0].removeprefix('--')})"
            results[name] = throughput(train_ppo.main(flags))
            print(f"{name:>32}: {results[name]:7.1f} env-steps/s ({args.n_envs} envs, {args.steps} steps)",
                  flush=True)
    stdr = results["stdr (encode-in-workers)"]
    ratio = results["dense"] / stdr
    print(f"wall time per step, stdr / dense: {ratio:.2f}x (goal <= 2x)")
    return {**results, "ratio": ratio}


if __name__ == "__main__":
    main()
