"""`stdr-viz`: look at datasets, stage labels and (later) reward curves.

    stdr-viz stages DATASET [--episode N] [--save out.rrd]   # without --save: spawns the Rerun viewer
    stdr-viz stages DATASET --episode N --png sheet.png      # static contact sheet, no viewer needed
    stdr-viz rewards DATASET --checkpoint C [--episode N] [--save out.rrd]   # a reward model's view
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stdr-viz", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    stages = sub.add_parser("stages", help="camera frames beside the stage timelines of one episode")
    stages.add_argument("dataset", type=Path)
    stages.add_argument("--episode", type=int, default=0)
    stages.add_argument("--save", type=Path, default=None, help="write an .rrd file instead of spawning a viewer")
    stages.add_argument("--png", type=Path, default=None, help="write a contact sheet (frames + stage colour bars)")
    stages.add_argument("--camera", default=None, help="camera for the contact sheet (default: the first)")
    rewards = sub.add_parser("rewards", help="frames beside a reward model's stage, progress and reward")
    rewards.add_argument("dataset", type=Path)
    rewards.add_argument("--checkpoint", type=Path, required=True)
    rewards.add_argument("--episode", type=int, default=0)
    rewards.add_argument("--save", type=Path, default=None)
    rewards.add_argument("--device", default="auto")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "stages" and args.png is not None:
            from viz.stages import contact_sheet

            print(f"wrote {contact_sheet(args.dataset, args.episode, args.png, camera=args.camera)}")
            return 0
        if args.command == "rewards":
            from viz.rewards import log_rewards

            path = log_rewards(args.dataset, args.checkpoint, args.episode, save=args.save, spawn=args.save is None,
                               device=args.device)
            if path is not None:
                print(f"wrote {path} (open it with: rerun {path})")
            return 0
        if args.command == "stages":
            from viz.stages import log_stages

            path = log_stages(args.dataset, args.episode, save=args.save, spawn=args.save is None)
            if path is not None:
                print(f"wrote {path} (open it with: rerun {path})")
            return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"stdr-viz: error: {e}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())
