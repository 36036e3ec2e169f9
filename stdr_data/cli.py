"""`stdr-data`: make, inspect and annotate STDR datasets.

    stdr-data convert metaworld --task drawer-open-v3 --episodes 30 --negatives 5 --out DIR
    stdr-data convert maniskill --task PushCube-v1 --episodes 30 --negatives 5 --out DIR
    stdr-data convert kitchen --minari D4RL/kitchen/complete-v2 --out DIR
    stdr-data convert kitchen --tasks microwave --episodes 30 --negatives 5 --out DIR   # scripted experts
    stdr-data info DIR
    stdr-data annotate DIR --annotator {vlm,oracle,changepoint,proprio,visual+proprio,sarm} [--vlm-url URL --model NAME]
    stdr-data annotate-eval DIR [DIR ...] [--annotation NAME] [--out report.json]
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


def _add_journal_args(p) -> None:
    """--resume / --overwrite / --no-progress of the journaled converters."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue an interrupted conversion")
    group.add_argument("--overwrite", action="store_true",
                       help="replace an existing dataset made by stdr once the new one is done (never other files)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_simulator_args(p, *, horizon: str, tail: int, negative_length: int) -> None:
    """The options MetaWorld and ManiSkill conversions share (scripted experts + random rollouts)."""
    p.add_argument("--episodes", type=int, default=30, help="successful expert episodes to keep")
    p.add_argument("--negatives", type=int, default=5, help="random-policy rollouts (the VAE's negatives)")
    p.add_argument("--out", type=Path, required=True, help="output dataset directory")
    p.add_argument("--size", type=int, default=128, help="image height and width in pixels")
    p.add_argument("--seed", type=int, default=0, help="base seed of every episode's initial configuration")
    p.add_argument("--horizon", type=int, default=None, help=f"max frames per expert episode (default: {horizon})")
    p.add_argument("--tail", type=int, default=tail, help="frames kept after the first success")
    p.add_argument("--negative-length", type=int, default=negative_length, help="frames per random rollout")
    p.add_argument("--max-retries", type=int, default=20, help="failed expert attempts allowed per episode")
    p.add_argument("--vcodec", default=None, help="video codec (default: LeRobot's, libsvtav1)")
    p.add_argument("--inline-writer", action="store_true",
                   help="write episodes in this process instead of a background one (slower)")
    _add_journal_args(p)


def _add_convert(sub) -> None:
    convert = sub.add_parser("convert", help="convert a source into a LeRobot dataset")
    sources = convert.add_subparsers(dest="source", required=True)
    mw = sources.add_parser("metaworld", help="MetaWorld v3 scripted experts + random rollouts",
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    mw.add_argument("--task", required=True, help="a MetaWorld v3 task, e.g. drawer-open-v3")
    mw.add_argument("--camera", action="append", default=None,
                    help="camera name; repeat or comma-separate for several (default: corner)")
    _add_simulator_args(mw, horizon="env's 500", tail=10, negative_length=100)
    mw.add_argument("--failures", type=int, default=0,
                    help="scripted near-miss failures per failure kind (stored as kind 'failure', own seeds)")
    mw.add_argument("--failure-kinds", default=None,
                    help="comma-separated, from stop-early, miss-grasp, drop, wrong-goal, overshoot (default: "
                         "the kinds that make sense for the task)")
    mw.add_argument("--failure-length", type=int, default=100, help="frames per failure episode")
    mw.add_argument("--render-profile", default="full", choices=("full", "fast"),
                    help="fast: decimated visual meshes (~3x faster frames on the CPU); the reward model and RL "
                         "then render the same way")

    ms = sources.add_parser("maniskill", help="ManiSkill 3 scripted experts + random rollouts (the maniskill extra)",
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ms.add_argument("--task", required=True, help="PullCube-v1, PushCube-v1 or PickCube-v1")
    ms.add_argument("--backend", default="auto", help="simulation backend: auto (gpu with CUDA), cpu or gpu")
    _add_simulator_args(ms, horizon="task's 50", tail=5, negative_length=50)

    kt = sources.add_parser("kitchen", help="Franka Kitchen: Minari/D4RL demos replayed (--minari), or scripted "
                            "experts + random rollouts (the kitchen extra)",
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    kt.add_argument("--minari", default=None, help="Minari dataset id in the local store (e.g. "
                    "D4RL/kitchen/complete-v2) or a dataset folder; without it, scripted experts record --tasks")
    kt.add_argument("--tasks", nargs="+", default=None,
                    help="sub-tasks in order (Minari default: the dataset's; scripted: microwave, 'light switch', "
                         "'slide cabinet')")
    kt.add_argument("--max-episodes", type=int, default=None, help="Minari: convert only the first N episodes")
    _add_simulator_args(kt, horizon="280", tail=5, negative_length=60)

    vid = sources.add_parser("video", help="a folder of video clips, one episode each",
                             formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    vid.add_argument("--videos", type=Path, required=True, help="folder of .mp4/.webm clips")
    which = vid.add_mutually_exclusive_group(required=True)
    which.add_argument("--index", type=Path, help='JSON list of {"file", "instruction"} (e.g. DROID index.json)')
    which.add_argument("--task", help="one instruction for every clip")
    vid.add_argument("--out", type=Path, required=True)
    vid.add_argument("--camera", default="camera", help="camera name in the dataset")
    vid.add_argument("--size", type=int, default=None,
                     help="resize + centre-crop to size x size, 16..1024 (default: the clips' native size)")
    vid.add_argument("--kind", default="expert", help="episode kind of every clip: expert, random or failure")
    vid.add_argument("--min-frames", type=int, default=2, help="shorter clips are an error")
    vid.add_argument("--vcodec", default=None)
    vid.add_argument("--allow-outside-videos", action="store_true",
                     help="accept index entries outside --videos (absolute paths, '..')")
    vid.add_argument("--overwrite", action="store_true",
                     help="replace an existing dataset made by stdr (never other files, never the input)")

    lr = sources.add_parser("lerobot", help="copy a local LeRobot dataset (v3.0; v2.1 is converted)")
    lr.add_argument("src", type=Path)
    lr.add_argument("--out", type=Path, required=True)
    lr.add_argument("--kind", default="expert", help="episode kind where the dataset records none")
    lr.add_argument("--overwrite", action="store_true",
                    help="replace an existing dataset made by stdr (never other files, never the source)")


def _run_convert_metaworld(args) -> int:
    from stdr_data.convert import convert_metaworld
    from stdr_data.info import dataset_summary, format_summary
    from stdr_data.sources.metaworld import MetaWorldConfig

    # Every check that can fail happens here, before any episode is simulated.
    config = MetaWorldConfig(task=args.task, cameras=_cameras(args.camera or ["corner"]), size=args.size,
                             horizon=args.horizon, tail=args.tail, negative_length=args.negative_length,
                             max_retries=args.max_retries, failure_length=args.failure_length,
                             render_profile=args.render_profile)
    kinds = tuple(k.strip() for k in args.failure_kinds.split(",") if k.strip()) if args.failure_kinds else None
    out = convert_metaworld(config, args.out, episodes=args.episodes, negatives=args.negatives, seed=args.seed,
                            resume=args.resume, overwrite=args.overwrite, vcodec=args.vcodec,
                            progress=not args.no_progress, background_writer=not args.inline_writer,
                            failures=args.failures, failure_kinds=kinds)
    print(format_summary(dataset_summary(out)))
    return 0


def _run_convert_maniskill(args) -> int:
    from stdr_data.convert import convert_maniskill
    from stdr_data.info import dataset_summary, format_summary
    from stdr_data.sources.maniskill import ManiSkillConfig

    config = ManiSkillConfig(task=args.task, size=args.size, horizon=args.horizon, tail=args.tail,
                             negative_length=args.negative_length, max_retries=args.max_retries, backend=args.backend)
    out = convert_maniskill(config, args.out, episodes=args.episodes, negatives=args.negatives, seed=args.seed,
                            resume=args.resume, overwrite=args.overwrite, vcodec=args.vcodec,
                            progress=not args.no_progress, background_writer=not args.inline_writer)
    print(format_summary(dataset_summary(out)))
    return 0


def _run_convert_kitchen(args) -> int:
    from stdr_data.convert import convert_kitchen
    from stdr_data.info import dataset_summary, format_summary
    from stdr_data.sources.kitchen import KitchenMinariConfig, KitchenScriptedConfig

    tasks = tuple(t for v in args.tasks for t in v.split(",")) if args.tasks else None
    if args.minari is not None:
        config = KitchenMinariConfig(dataset=args.minari, tasks=tasks, size=args.size, max_episodes=args.max_episodes)
    else:
        if not tasks:
            raise ValueError("scripted kitchen experts need --tasks (or replay a Minari dataset with --minari)")
        config = KitchenScriptedConfig(tasks=tasks, size=args.size, horizon=args.horizon or 280, tail=args.tail,
                                       negative_length=args.negative_length, max_retries=args.max_retries)
    out = convert_kitchen(config, args.out, episodes=args.episodes, negatives=args.negatives, seed=args.seed,
                          resume=args.resume, overwrite=args.overwrite, vcodec=args.vcodec,
                          progress=not args.no_progress, background_writer=not args.inline_writer)
    print(format_summary(dataset_summary(out)))
    return 0


def _run_convert_other(args) -> int:
    from stdr_data.info import dataset_summary, format_summary

    if args.source == "video":
        from stdr_data.sources.video import convert_videos

        out = convert_videos(args.videos, args.out, index=args.index, task=args.task, camera=args.camera,
                             size=args.size, kind=args.kind, min_frames=args.min_frames,
                             overwrite=args.overwrite, vcodec=args.vcodec,
                             allow_outside=args.allow_outside_videos)
    else:
        from stdr_data.sources.lerobot import copy_lerobot

        out = copy_lerobot(args.src, args.out, kind=args.kind, overwrite=args.overwrite)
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


def _add_annotate(sub) -> None:
    ann = sub.add_parser("annotate", help="write stage labels (stage_index + SARM episode columns)",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ann.add_argument("dataset", type=Path)
    ann.add_argument("--annotator", choices=["vlm", "oracle", "changepoint", "proprio", "visual+proprio", "sarm"],
                     required=True, help="proprio: gripper events + arm motion from the state/action (no VLM, "
                     "no images); visual+proprio: joined with the frame embeddings; sarm: import the subtask "
                     "annotations of LeRobot's SARM annotation tool")
    ann.add_argument("--name", default=None, help="name the annotation is kept under (default: the "
                     "annotator's; visual+proprio: visual_proprio)")
    ann.add_argument("--camera", default=None, help="camera the annotator looks at (default: the first)")
    ann.add_argument("--k", type=int, default=None,
                     help="number of stages (vlm: skip the robust choice; changepoint: default from the task)")
    vlm = ann.add_argument_group("vlm")
    vlm.add_argument("--backend", choices=["http", "transformers"], default="http")
    vlm.add_argument("--vlm-url", default="http://127.0.0.1:8000/v1", help="OpenAI-compatible server")
    vlm.add_argument("--model", default="Qwen/Qwen3-VL-8B-Instruct")
    vlm.add_argument("--api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    vlm.add_argument("--frames", type=int, default=16, help="frames sampled per episode")
    vlm.add_argument("--reference", type=int, default=10, help="reference demos used to choose K")
    vlm.add_argument("--max-tries", type=int, default=4)
    vlm.add_argument("--concurrency", type=int, default=4, help="requests in flight")
    vlm.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    vlm.add_argument("--retries", type=int, default=3, help="transport retries per request")
    vlm.add_argument("--backoff", type=float, default=1.0, help="first retry delay in seconds (doubles each time)")
    vlm.add_argument("--cache-dir", type=Path, default=None,
                     help="cache of validated answers (default ~/.cache/stdr/vlm)")
    caching = vlm.add_mutually_exclusive_group()
    caching.add_argument("--no-cache", action="store_true", help="neither read nor write the answer cache")
    caching.add_argument("--refresh-cache", action="store_true",
                         help="ask the server again for every answer and store the new ones")
    vlm.add_argument("--device", default="auto", help="transformers backend and frame encoder device")
    pr = ann.add_argument_group("proprio")
    pr.add_argument("--state-key", default=None,
                    help="per-frame state feature (default: observation.state, columns named per platform)")
    pr.add_argument("--gripper-index", type=int, default=None,
                    help="column of the state holding the gripper opening (robots outside the registry)")
    cp = ann.add_argument_group("changepoint")
    cp.add_argument("--encoder", default="efficientnet-lite0")
    cp.add_argument("--max-frames", type=int, default=64, help="frames embedded per episode")

    ev = sub.add_parser("annotate-eval", help="score stage labels against simulator truth")
    ev.add_argument("datasets", type=Path, nargs="+")
    ev.add_argument("--annotation", default=None, help="a named annotation (default: the active labels)")
    ev.add_argument("--out", type=Path, default=None, help="also save the report as JSON")


def _run_annotate(args) -> int:
    from stdr_data.annotate.run import annotate_dataset

    report = annotate_dataset(args)
    print(json.dumps({k: v for k, v in report.items() if k != "episodes"}, indent=2))
    return 0


def _run_annotate_eval(args) -> int:
    from stdr_data.annotate.evaluate import evaluate, format_report

    report = evaluate(args.datasets, args.annotation)
    print(format_report(report))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
        print(f"saved {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stdr-data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_convert(sub)
    _add_info(sub)
    _add_annotate(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from stdr_data.annotate.backends import BackendUnavailable
    from stdr_data.annotate.vlm import AnnotationFailed
    from stdr_data.sources.maniskill import VulkanUnavailable
    from stdr_data.sources.simulator import ExpertFailed

    try:
        if args.command == "convert" and args.source == "metaworld":
            return _run_convert_metaworld(args)
        if args.command == "convert" and args.source == "maniskill":
            return _run_convert_maniskill(args)
        if args.command == "convert" and args.source == "kitchen":
            return _run_convert_kitchen(args)
        if args.command == "convert":
            return _run_convert_other(args)
        if args.command == "info":
            return _run_info(args)
        if args.command == "annotate":
            return _run_annotate(args)
        if args.command == "annotate-eval":
            return _run_annotate_eval(args)
    except KeyboardInterrupt:
        print("\ninterrupted: finished episodes are kept; rerun the same command with --resume to continue",
              file=sys.stderr)
        return 130
    except (BackendUnavailable, AnnotationFailed) as e:
        print(f"stdr-data: error: {e}; no labels were written (the valid answers so far are cached)",
              file=sys.stderr)
        return 1
    except ExpertFailed as e:
        print(f"stdr-data: error: {e}; finished episodes are kept (--resume continues)", file=sys.stderr)
        return 1
    except (VulkanUnavailable, ModuleNotFoundError) as e:
        print(f"stdr-data: error: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"stdr-data: error: {e}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
