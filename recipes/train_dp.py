"""Diffusion Policy (the paper's offline imitation baseline) on the expert demos the reward model saw.

    python -m recipes.train_dp --dataset data/drawer-open --out runs/dp/drawer-open-v3 --config cpu-small
    python -m recipes.train_dp --dataset data/drawer-open --out runs/dp/drawer-open-v3 --config paper --device cuda
    python -m recipes.train_dp --out runs/dp/drawer-open-v3 --eval-only --eval-episodes 50
    python -m recipes.train_dp --dataset data/drawer-open --out runs/dp/drawer-open-v3 --config cpu-small --resume

Training is LeRobot's own: `lerobot-train --policy.type=diffusion` on the dataset's expert episodes
(images + state -> action; the random rollouts are left out), no re-implementation. Evaluation
plays the trained policy in the simulator with LeRobot's saved pre/post-processors (normalisation
from the dataset's statistics): the dataset's camera rendered by our one tuned renderer, the state
vector, episodes ending at success or the horizon, fixed initial configurations (seeds
--eval-seed + i). Writes <out>/policy_eval_best.json with the fields recipes.table reads (reward =
"dp"), so DP lands in the same Table I as the PPO runs.

--backbone-weights: LeRobot's default ImageNet ResNet-18 ("imagenet", needs torchvision's weights
file or the network) or "none" (trained from scratch; asked for explicitly).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CONFIGS: dict[str, dict] = {
    # the paper's scale (DP's usual budget) for a GPU machine
    "paper": {"steps": 100_000, "batch_size": 64, "eval_episodes": 50, "inference_steps": 0},
    # about an hour on 2 CPU cores: LeRobot's default U-Net (512,1024,2048: 265M parameters) took ~10 s
    # per step at batch 8 here; a quarter of its channels (29M) halves that. Far too few steps to
    # imitate well, but the same recipe as the paper's.
    "cpu-small": {"steps": 500, "batch_size": 8, "eval_episodes": 10, "down_dims": [128, 256, 512]},
}


@dataclass
class Args:
    dataset: Path = Path("data/drawer-open")
    out: Path = Path("runs/dp/drawer-open-v3")
    config: str | None = None  # cpu-small | paper
    steps: int = 2_000
    batch_size: int = 16
    backbone_weights: str = "imagenet"  # imagenet | none
    down_dims: list[int] | None = None  # the U-Net's channels per level (None: LeRobot's 512,1024,2048)
    inference_steps: int = 10  # DDIM denoising steps per action chunk (0: LeRobot's default, 100 DDPM steps)
    device: str = "auto"
    seed: int = 0
    num_workers: int = 0
    save_every: int | None = None  # checkpoint every N steps (default: a fifth of the steps), what --resume continues
    resume: bool = False  # continue an interrupted training from its last checkpoint (lerobot-train --resume)
    eval_only: bool = False
    eval_episodes: int = 10
    eval_seed: int = 20_000
    horizon: int = 200
    overwrite: bool = False


def expert_episodes(root: Path) -> list[int]:
    from stdr_data import contract as C
    from stdr_data.episode_columns import read_episode_table

    table = read_episode_table(root)
    if C.EPISODE_KIND not in table.columns:
        return [int(e) for e in table.index]
    return [int(e) for e in table.index if table.loc[e, C.EPISODE_KIND] == "expert"]


def lerobot_train_command(args: Args, device: str) -> list[str]:
    episodes = expert_episodes(args.dataset)
    cmd = [str(Path(sys.executable).with_name("lerobot-train")),
           f"--dataset.repo_id=local/{args.dataset.name}", f"--dataset.root={args.dataset}",
           f"--dataset.episodes=[{','.join(map(str, episodes))}]",
           "--policy.type=diffusion", f"--policy.device={device}", "--policy.push_to_hub=false",
           f"--output_dir={args.out / 'train'}", f"--steps={args.steps}", f"--batch_size={args.batch_size}",
           f"--save_freq={args.save_every or max(1, args.steps // 5)}", "--env_eval_freq=0",
           f"--log_freq={max(1, min(200, args.steps // 10))}",
           f"--num_workers={args.num_workers}", "--wandb.enable=false", f"--seed={args.seed}"]
    if args.down_dims:
        cmd.append(f"--policy.down_dims=[{','.join(map(str, args.down_dims))}]")
    if args.inference_steps > 0:  # DDPM's 100 steps per chunk cost ~15 s on a CPU core
        cmd += ["--policy.noise_scheduler_type=DDIM", f"--policy.num_inference_steps={args.inference_steps}"]
    if args.backbone_weights == "none":
        cmd += ["--policy.pretrained_backbone_weights=null", "--policy.use_group_norm=true"]
    elif args.backbone_weights != "imagenet":
        raise SystemExit(f"--backbone-weights must be 'imagenet' or 'none', got {args.backbone_weights!r}")
    return cmd


def resume_command(args: Args) -> list[str]:
    """lerobot-train continuing the run in <out>/train from its last checkpoint (its own saved config)."""
    config = args.out / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if not config.exists():
        raise SystemExit(f"{config} does not exist: nothing to resume (train without --resume first)")
    return [str(Path(sys.executable).with_name("lerobot-train")), f"--config_path={config}", "--resume=true",
            f"--steps={args.steps}"]


def evaluate_dp(model_dir: Path, dataset: Path, episodes: int, seed: int, horizon: int, device: str) -> dict:
    """Success rate of a trained DP checkpoint (pretrained_model folder) in the simulator."""
    import torch
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    import stdr_data  # noqa: F401  (headless GL)
    from stdr_data.info import dataset_summary
    from stdr_models.envs import EnvSpec
    from stdr_models.wrappers import FRAME_KEY, CameraFrameWrapper

    summary = dataset_summary(dataset)
    policy = DiffusionPolicy.from_pretrained(model_dir).to(device).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    cams = [k.removeprefix("observation.images.") for k in policy.config.image_features]
    if len(cams) != 1:
        raise ValueError(f"{model_dir}: expected one camera, the policy uses {cams}")
    if cams[0] not in summary["cameras"]:
        raise ValueError(f"{dataset}: no camera {cams[0]!r} (the policy's); the dataset has {list(summary['cameras'])}")
    size = int(summary["cameras"][cams[0]][0])
    env = CameraFrameWrapper(EnvSpec("metaworld", summary["task"], horizon).make(), cams[0], size)
    successes, lengths = [], []
    t0 = time.time()
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        policy.reset()
        done, t, success = False, 0, False
        while not done:
            img = torch.from_numpy(info[FRAME_KEY]).permute(2, 0, 1).float().div(255.0)[None]
            batch = {f"observation.images.{cams[0]}": img, "observation.state": torch.from_numpy(obs)[None].float(),
                     "task": summary.get("instruction", "")}
            with torch.no_grad():
                action = post(policy.select_action(pre(batch)))
            obs, _, terminated, truncated, info = env.step(np.clip(action[0].cpu().numpy(), -1.0, 1.0))
            success = success or bool(info["is_success"])
            done, t = terminated or truncated, t + 1
        successes.append(success)
        lengths.append(t)
    env.close()
    return {"task": summary["task"], "reward": "dp", "seed": 0, "checkpoint": "best", "episodes": episodes,
            "seed_offset": seed, "success_rate": float(np.mean(successes)), "mean_length": float(np.mean(lengths)),
            "wall_time_s": round(time.time() - t0, 1)}


def main(argv=None) -> dict:
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.online import resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    if args.config is not None:
        if args.config not in CONFIGS:
            raise SystemExit(f"unknown --config {args.config!r}; choose one of {', '.join(CONFIGS)}")
        defaults = Args()
        for key, value in CONFIGS[args.config].items():
            if getattr(args, key) == getattr(defaults, key):
                setattr(args, key, value)
    device = resolve_device(args.device)
    model_dir = args.out / "train" / "checkpoints" / "last" / "pretrained_model"
    if not args.eval_only:
        if args.resume:
            cmd = resume_command(args)
        else:
            if (args.out / "train").exists():
                if not args.overwrite:
                    raise SystemExit(f"{args.out / 'train'} exists: --resume continues it, --eval-only evaluates it, "
                                     "--overwrite retrains")
                import shutil

                shutil.rmtree(args.out / "train")
            args.out.mkdir(parents=True, exist_ok=True)
            cmd = lerobot_train_command(args, device)
            (args.out / "lerobot_train_command.txt").write_text(" ".join(cmd) + "\n")
        t0 = time.time()
        with (args.out / "lerobot_train.log").open("a" if args.resume else "w") as log:
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            raise SystemExit(f"lerobot-train failed (exit {rc}); see {args.out / 'lerobot_train.log'}")
        print(f"trained DP to {args.steps} steps in {time.time() - t0:.0f} s ({args.out / 'train'})", flush=True)
    if not model_dir.exists():
        raise SystemExit(f"{model_dir}: no trained policy (train first, without --eval-only)")
    result = evaluate_dp(model_dir, args.dataset, args.eval_episodes, args.eval_seed, args.horizon, device)
    train_config = model_dir / "train_config.json"  # the steps it was trained for (--eval-only may not know them)
    result["steps"] = json.loads(train_config.read_text())["steps"] if train_config.exists() else args.steps
    (args.out / "policy_eval_best.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
