"""Benchmark: what does conversion cost on top of the bare scripted-policy + render loop?

Runs, side by side in one process on the same task, seeds and episode count:
  bare     the scripted expert stepping MetaWorld and rendering the camera, nothing kept
  convert  `stdr-data convert metaworld` in full (truth labels, journal, LeRobot writing in a
           background process, episode columns and metadata), into a temporary directory
  inline   the same conversion with LeRobot writing inline (--inline-writer), for reference
and prints frames/s of each and the ratio convert/bare in wall time per frame. Goal: <= 1.25.

    python -m recipes.bench_convert --task drawer-open-v3 --episodes 10
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("SVT_LOG", "1")


@dataclass
class Args:
    task: str = "drawer-open-v3"  # MetaWorld v3 task
    episodes: int = 10  # expert episodes per variant
    size: int = 128  # image size (pixels)
    camera: str = "corner"
    seed: int = 0
    inline: bool = True  # also time the inline-writing variant


def bare_loop(args: Args) -> tuple[int, float]:
    """Scripted policy + render only, over the same episodes the conversion records."""
    from stdr_data.sources.metaworld import MetaWorldConfig, MetaWorldSource
    from stdr_data.sources.simulator import episode_seed

    t0 = time.perf_counter()  # like the conversion, this includes making the env and renderer
    with MetaWorldSource(MetaWorldConfig(args.task, cameras=(args.camera,), size=args.size)) as src:
        env, policy, renderer = src.env, src.expert, src.renderer
        frames = 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for slot in range(args.episodes):
                obs = src.reset(episode_seed(args.seed, "expert", slot))
                success_at = None
                for t in range(src.horizon):
                    renderer.render(env.data)
                    obs, _, _, _, info = env.step(policy.get_action(obs))
                    frames += 1
                    if success_at is None and info["success"]:
                        success_at = t
                    if success_at is not None and t >= success_at + src.config.tail:
                        break
        return frames, time.perf_counter() - t0


def conversion(args: Args, background: bool) -> tuple[int, float]:
    from stdr_data.convert import convert_metaworld
    from stdr_data.info import dataset_summary
    from stdr_data.sources.metaworld import MetaWorldConfig

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = convert_metaworld(MetaWorldConfig(args.task, cameras=(args.camera,), size=args.size),
                                Path(tmp) / "ds", episodes=args.episodes, negatives=0, seed=args.seed,
                                progress=False, background_writer=background)
        seconds = time.perf_counter() - t0
        return dataset_summary(out)["frames"], seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, default in vars(Args()).items():
        if isinstance(default, bool):
            p.add_argument(f"--{name.replace('_', '-')}", action=argparse.BooleanOptionalAction, default=default)
        else:
            p.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default)
    args = Args(**vars(p.parse_args()))

    rows = [("bare", *bare_loop(args)), ("convert", *conversion(args, background=True))]
    if args.inline:
        rows.append(("inline", *conversion(args, background=False)))
    bare_spf = rows[0][2] / rows[0][1]
    print(f"\n{args.task}, {args.episodes} expert episodes, {args.camera} {args.size}x{args.size}, "
          f"{os.cpu_count()} CPUs")
    print(f"{'variant':10s} {'frames':>7s} {'seconds':>8s} {'frames/s':>9s} {'x bare':>7s}")
    for name, frames, seconds in rows:
        print(f"{name:10s} {frames:7d} {seconds:8.2f} {frames / seconds:9.1f} {seconds / frames / bare_spf:7.2f}")
    ratio = rows[1][2] / rows[1][1] / bare_spf
    print(f"conversion / bare loop, wall time per frame: {ratio:.2f} (goal <= 1.25)")


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
