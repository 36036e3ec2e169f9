"""`stdr-data`: make, inspect and (later) annotate STDR datasets.

    stdr-data convert metaworld --task drawer-open-v3 --episodes 30 --negatives 5 --out DIR
    stdr-data info DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cameras(values: list[str]) -> tuple[str, ...]:
    cams = tuple(c.strip() for v in values for c in v.split(",") if c.strip())
    if len(set(cams)) != len(cams):
        raise argparse.ArgumentTypeError(f"duplicate camera in {cams}")
    return cams


def _add_convert(sub) -> None:
    convert = sub.add_parser("convert", help="convert a source into a LeRobot dataset")
    sources = convert.add_subparsers(dest="source", required=True)
    mw = sources.add_parser("metaworld", help="MetaWorld v3 scripted experts + random rollouts",
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    mw.add_argument("--task", required=True, help="a MetaWorld v3 task, e.g. drawer-open-v3")
    mw.add_argument("--episodes", type=int, default=30, help="successful expert episodes to keep")
    mw.add_argument("--negatives", type=int, default=5, help="random-policy rollouts (the VAE's negatives)")
    mw.add_argument("--out", type=Path, required=True, help="output dataset directory")
    mw.add_argument("--camera", action="append", default=None,
                    help="camera name; repeat or comma-separate for several (default: corner)")
    mw.add_argument("--size", type=int, default=128, help="image height and width in pixels")
    mw.add_argument("--seed", type=int, default=0, help="base seed of every episode's initial configuration")
    mw.add_argument("--horizon", type=int, default=None, help="max frames per expert episode (default: env's 500)")
    mw.add_argument("--tail", type=int, default=10, help="frames kept after the first success")
    mw.add_argument("--negative-length", type=int, default=100, help="frames per random rollout")
    mw.add_argument("--max-retries", type=int, default=20, help="failed expert attempts allowed per episode")
    mw.add_argument("--vcodec", default=None, help="video codec (default: LeRobot's, libsvtav1)")
    mw.add_argument("--inline-writer", action="store_true",
                    help="write episodes in this process instead of a background one (slower)")
    group = mw.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue an interrupted conversion")
    group.add_argument("--overwrite", action="store_true", help="replace an existing output once the new one is done")
    mw.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_convert_metaworld(args) -> int:
    from stdr_data.convert import convert_metaworld
    from stdr_data.info import dataset_summary, format_summary
    from stdr_data.sources.metaworld import MetaWorldConfig

    # Every check that can fail happens here, before any episode is simulated.
    config = MetaWorldConfig(task=args.task, cameras=_cameras(args.camera or ["corner"]), size=args.size,
                             horizon=args.horizon, tail=args.tail, negative_length=args.negative_length,
                             max_retries=args.max_retries)
    out = convert_metaworld(config, args.out, episodes=args.episodes, negatives=args.negatives, seed=args.seed,
                            resume=args.resume, overwrite=args.overwrite, vcodec=args.vcodec,
                            progress=not args.no_progress, background_writer=not args.inline_writer)
    print(format_summary(dataset_summary(out)))
    return 0


def _add_info(sub) -> None:
    info = sub.add_parser("info", help="summarise a dataset")
    info.add_argument("dataset", type=Path)
    info.add_argument("--json", action="store_true", help="print the summary as JSON")


def _run_info(args) -> int:
    from stdr_data.info import dataset_summary, format_summary

    summary = dataset_summary(args.dataset)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stdr-data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_convert(sub)
    _add_info(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from stdr_data.sources.metaworld import ExpertFailed

    try:
        if args.command == "convert" and args.source == "metaworld":
            return _run_convert_metaworld(args)
        if args.command == "info":
            return _run_info(args)
    except KeyboardInterrupt:
        print("\ninterrupted: finished episodes are kept; rerun the same command with --resume to continue",
              file=sys.stderr)
        return 130
    except ExpertFailed as e:
        print(f"stdr-data: error: {e}; finished episodes are kept (--resume continues)", file=sys.stderr)
        return 1
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"stdr-data: error: {e}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
