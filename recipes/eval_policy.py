"""Evaluate a trained PPO policy (any reward) over N deterministic episodes.

    python -m recipes.eval_policy runs/drawer-open-v3/stdr/seed0                 # best checkpoint, 50 episodes
    python -m recipes.eval_policy runs/drawer-open-v3/stdr/seed0 --checkpoint last --episodes 100

Reads the run folder of recipes.train_ppo (config.json for the task and horizon, <checkpoint>.zip and
its VecNormalize statistics), plays `--episodes` episodes on held-out initial configurations (seeds
--seed-offset + i, disjoint from the training-time evaluation set by default) and writes
`policy_eval_<checkpoint>.json` in the run folder: success rate, mean episode length, the highest
truth stage reached and the grasp rate (privileged ground truth), the run's task / reward / seed
(what recipes.table gathers).
"""

from __future__ import annotations

import json
import pickle
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Args:
    run: Path = Path("runs/drawer-open-v3/stdr/seed0")  # a recipes.train_ppo run folder
    checkpoint: str = "best"  # best | last
    episodes: int = 50
    seed_offset: int = 20_000  # evaluation seeds seed_offset + i (training evaluated on 10_000 + i)
    device: str = "auto"


def evaluate_run(run: Path, checkpoint: str = "best", episodes: int = 50, seed_offset: int = 20_000,
                 device: str = "auto") -> dict:
    from stable_baselines3 import PPO

    from recipes import train_ppo
    from stdr_models.envs import EnvSpec
    from stdr_models.online import resolve_device

    args = train_ppo.load_args(run)
    model_path, stats_path = run / f"{checkpoint}.zip", run / f"{checkpoint}_vecnormalize.pkl"
    for p in (model_path, stats_path):
        if not p.exists():
            raise FileNotFoundError(f"{run}: no {p.name} (has the run reached its first evaluation?)")
    model = PPO.load(model_path, device=resolve_device(device))
    with stats_path.open("rb") as f:
        norm = pickle.load(f)
    spec = EnvSpec(args.env, args.task, args.horizon)
    t0 = time.time()
    result = train_ppo.evaluate(model, norm, spec, episodes, seed=seed_offset)
    return {"task": args.task, "reward": args.reward, "seed": args.seed, "checkpoint": checkpoint,
            "steps": int(model.num_timesteps), "episodes": episodes, "seed_offset": seed_offset,
            **result, "wall_time_s": round(time.time() - t0, 1)}


def main(argv=None) -> dict:
    import sys

    from stdr_data.dataclass_cli import parse_dataclass

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--run", *argv]
    args = parse_dataclass(Args, argv, __doc__)
    result = evaluate_run(args.run, args.checkpoint, args.episodes, args.seed_offset, args.device)
    out = args.run / f"policy_eval_{args.checkpoint}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
