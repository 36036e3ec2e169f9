"""Build a VIP or LIV goal reward from a dataset's expert demos (optionally TCL fine-tuned).

    python -m recipes.train_goal_reward --method vip --dataset data/drawer-open --out checkpoints/vip-drawer \\
        --weights ~/.vip/resnet50/model.pt
    python -m recipes.train_goal_reward --method liv --dataset data/drawer-open --out checkpoints/liv-drawer \\
        --weights ~/.liv/resnet50/model.pt --goal text --tcl-steps 500
    python -m recipes.train_ppo --task drawer-open-v3 --reward vip --reward-checkpoint checkpoints/vip-drawer

Where the weights come from: VIP's `model.pt` from https://pytorch.s3.amazonaws.com/models/rl/vip/model.pt
(or `python -c "import vip; vip.load_vip()"` where the official package installs, into
~/.vip/resnet50/); LIV's from https://drive.google.com/uc?id=1l1ufzVLxpE5BK7JY6ZnVBljVzmK5c4P3
(what `liv.load_liv()` downloads into ~/.liv/resnet50/). `--random-init` builds the encoder with
random weights instead, explicitly (tests; machines without the files).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Args:
    method: str = "vip"  # vip | liv
    dataset: Path = Path("data/drawer-open")
    out: Path = Path("checkpoints/vip")
    weights: Path | None = None  # official checkpoint file (default: the official package's cache path)
    random_init: bool = False
    camera: str | None = None  # default: the dataset's first camera
    goal: str = "image"  # image | text (LIV: the dataset's task instruction)
    goal_frames: int = 5  # last frames of each expert demo averaged into the goal embedding
    stride: int = 1  # embed every stride-th frame of each demo (ResNet-50 at 224x224 is slow on a CPU)
    tcl_steps: int = 0  # TCL fine-tuning steps of a linear head on the frozen embeddings (0: none)
    head_dim: int = 256
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False


def main(argv=None) -> Path:
    import torch

    from stdr_data import contract as C
    from stdr_data.annotate.frames import DatasetFrames
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.episode_columns import read_episode_table
    from stdr_models.features import dataset_fingerprint
    from stdr_models.goal_reward import GoalRewardConfig, GoalRewardModel, tcl_finetune
    from stdr_models.online import resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    if (args.out / "config.json").exists() and not args.overwrite:
        raise SystemExit(f"{args.out} holds a checkpoint: pass --overwrite to replace it")
    frames = DatasetFrames(args.dataset, args.camera)
    table = read_episode_table(args.dataset)
    experts = [int(e) for e in table.index
               if C.EPISODE_KIND not in table.columns or table.loc[e, C.EPISODE_KIND] == "expert"]
    if not experts:
        raise SystemExit(f"{args.dataset}: no expert episodes")
    first = frames.fetch(experts[0], [0])[0]
    instruction = str(list(table.loc[experts[0], "tasks"])[0]) if "tasks" in table.columns else None
    cfg = GoalRewardConfig(method=args.method, camera=frames.camera, image_size=int(first.shape[0]),
                           weights=str(args.weights) if args.weights else None, random_init=args.random_init,
                           seed=args.seed, goal=args.goal, instruction=instruction, goal_frames=args.goal_frames,
                           head_dim=args.head_dim if args.tcl_steps > 0 else None,
                           dataset_fingerprint=dataset_fingerprint(args.dataset))
    torch.manual_seed(args.seed)
    device = resolve_device(args.device)
    model = GoalRewardModel(cfg).to(device)
    from tqdm import tqdm

    if args.stride < 1:
        raise SystemExit("--stride must be >= 1")
    embs = [model.embed_frozen(np.stack(frames.fetch(e, list(range(0, frames.length(e), args.stride))))).cpu()
            for e in tqdm(experts, desc=f"embedding ({args.method})", unit="ep")]
    report: dict = {"method": args.method, "experts": len(experts), "frames": int(sum(len(e) for e in embs))}
    if args.tcl_steps > 0:
        model.head.to("cpu")
        losses = tcl_finetune(model, embs, steps=args.tcl_steps, seed=args.seed)
        model.head.to(device)
        report |= {"tcl_loss_first": losses[0], "tcl_loss_last": losses[-1]}
    with torch.no_grad():
        if cfg.goal == "text":
            goal = model.head(model.encoder.encode_text([instruction]))[0]
        else:
            goal = torch.cat([model.head(e[-cfg.goal_frames:].to(device)) for e in embs]).mean(0)
    model.goal.copy_(goal)
    model.save_pretrained(args.out)
    (args.out / "train_report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    print(f"saved {args.out}")
    return args.out


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
