"""Record a trained PPO policy's own rollouts as a LeRobot dataset: hard negatives for the reward model.

    python -m recipes.record_policy runs/button-press-v3/stdr/seed1 --episodes 10 --out data/bp-policy-seed1
    python -m recipes.train_reward --dataset data/button-press --negatives data/bp-policy-seed1 --out ckpt/bp-hard
    python -m recipes.record_policy runs/PushCube-v1/stdr/seed0 --episodes 10 --out data/push-policy  # ManiSkill too

A policy that exploits a learned reward visits states the experts and the random rollouts never
showed the reward model (recipes.diagnose_reward finds them). Recording those rollouts, with the
camera and size the run's reward model looks at, and training the reward model again with the failed
ones as negatives (stage 0 for the discriminator, out of distribution for the VAE) closes the hole
it found, in the spirit of the paper's random-rollout negatives and T-REX's failed trajectories.
Episodes are kind "policy", on initial configurations disjoint from the training-time evaluation
(seed 30000), with the simulator's truth labels like every converted dataset; episodes end at
success or the run's horizon.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Args:
    run: Path = Path("runs/button-press-v3/stdr/seed1")  # a recipes.train_ppo run folder
    out: Path = Path("data/policy-rollouts")
    checkpoint: str = "last"  # last | best
    episodes: int = 10
    seed: int = 30_000  # base seed of the episodes' initial configurations
    camera: str | None = None  # default: the run's reward-model camera, else "corner"
    size: int | None = None  # default: the run's reward-model image size, else 128
    deterministic: bool = True
    overwrite: bool = False
    progress: bool = True


def load_policy(run: Path, checkpoint: str = "last", deterministic: bool = True):
    """The run's policy as state -> action, with its VecNormalize observation statistics."""
    from stable_baselines3 import PPO

    model_path, stats_path = run / f"{checkpoint}.zip", run / f"{checkpoint}_vecnormalize.pkl"
    for p in (model_path, stats_path):
        if not p.exists():
            raise FileNotFoundError(f"{run}: no {p.name} (has the run reached its first evaluation?)")
    model = PPO.load(model_path, device="cpu")
    with stats_path.open("rb") as f:
        norm = pickle.load(f)

    def act(obs: np.ndarray) -> np.ndarray:
        action, _ = model.predict(norm.normalize_obs(obs).astype(np.float32), deterministic=deterministic)
        return action

    return act


def _platform(env: str):
    """(converter, config(task, camera, size, horizon), camera) of the run's platform."""
    from stdr_data import convert

    if env == "metaworld":
        from stdr_data.sources.metaworld import MetaWorldConfig

        return (convert.convert_metaworld,
                lambda task, cam, size, horizon, profile="full": MetaWorldConfig(
                    task=task, cameras=(cam,), size=size, horizon=horizon, render_profile=profile),
                "corner")
    if env == "maniskill":
        from stdr_data.sources.maniskill import CAMERA, ManiSkillConfig

        return (convert.convert_maniskill,
                lambda task, cam, size, horizon: ManiSkillConfig(task=task, size=size, horizon=horizon), CAMERA)
    if env == "kitchen":
        from stdr_data.sources.kitchen import CAMERA, KitchenScriptedConfig

        return (convert.convert_kitchen,
                lambda task, cam, size, horizon: KitchenScriptedConfig(tasks=tuple(task.split(",")), size=size,
                                                                       horizon=horizon or 280), CAMERA)
    raise SystemExit(f"record_policy has no converter for {env!r} runs")


def main(argv=None) -> Path:
    import sys

    from recipes.train_ppo import load_args
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.info import dataset_summary, format_summary

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--run", *argv]
    args = parse_dataclass(Args, argv, __doc__)
    run_args = load_args(args.run)
    convert, config_for, default_camera = _platform(run_args.env)
    camera, size = args.camera or default_camera, args.size or 128
    profile = "full"  # the rollouts render as the reward model saw its data (refine_reward trains on them)
    if run_args.reward_checkpoint is not None and (Path(run_args.reward_checkpoint) / "config.json").exists():
        reward_cfg = json.loads((Path(run_args.reward_checkpoint) / "config.json").read_text())
        camera = args.camera or reward_cfg.get("camera", camera)
        size = args.size or run_args.render_size or reward_cfg.get("image_size", size)
        profile = reward_cfg.get("render_profile", profile)
    if camera != default_camera and run_args.env != "metaworld":
        raise SystemExit(f"{args.run}: {run_args.env} records its {default_camera!r} camera, not {camera!r}")
    config = (config_for(run_args.task, camera, size, run_args.horizon, profile) if run_args.env == "metaworld"
              else config_for(run_args.task, camera, size, run_args.horizon))
    out = convert(config, args.out, episodes=0, negatives=0, seed=args.seed, overwrite=args.overwrite,
                  progress=args.progress, policy=load_policy(args.run, args.checkpoint, args.deterministic),
                  policy_episodes=args.episodes, policy_name=f"{args.run.resolve()}:{args.checkpoint}")
    print(format_summary(dataset_summary(out)))
    return out


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
