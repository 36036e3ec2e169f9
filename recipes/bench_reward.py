"""Benchmark: online STDR reward cost, side by side in one run.

For 1, 8 and 32 environments, frames/s of
  online   STDRReward: each new frame encoded once, rolling feature windows
  naive    re-encoding the whole window of L frames at every step
  render   the MetaWorld render loop at the same resolution (the tuned renderer, one env)
and the ratios online/naive (goal >= L) and reward cost / render cost per frame (goal <= 0.5).
Also the peak memory of the process. A checkpoint is trained if none is given (random trunk is
NOT used: the encoder is the real pretrained one, only the heads are untrained, which does not
change the cost).

    python -m recipes.bench_reward --checkpoint checkpoints/pick-place
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class Args:
    checkpoint: Path | None = None  # default: an untrained STDR model (same cost)
    size: int = 128  # camera / render resolution; frames are resized to the model's image_size
    window: int = 16
    steps: int = 20  # timed steps per setting
    envs: list[int] | None = None  # default 1 8 32
    threads: int | None = None  # torch intra-op threads (default: torch's)
    device: str = "auto"


def render_fps(size: int, steps: int) -> float:
    from stdr_data.sources.metaworld import MetaWorldConfig, MetaWorldSource

    with MetaWorldSource(MetaWorldConfig("pick-place-v3", size=size)) as src:
        src.renderer.render(src.env.data)
        t0 = time.perf_counter()
        for _ in range(steps * 4):
            src.env.step(src.env.action_space.sample())
            src.renderer.render(src.env.data)
        return steps * 4 / (time.perf_counter() - t0)


def main(argv=None) -> None:
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.configuration_stdr import STDRConfig
    from stdr_models.modeling_stdr import STDRRewardModel
    from stdr_models.online import STDRReward, resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.checkpoint:
        model = STDRReward.from_pretrained(args.checkpoint, device=device).model
    else:
        model = STDRRewardModel(STDRConfig(image_size=args.size, window=args.window, device=device)).to(device).eval()
    cfg = model.config
    enc = model.encoder()
    rng = np.random.default_rng(0)
    rfps = render_fps(args.size, args.steps)
    print(f"render loop (MetaWorld, {args.size}x{args.size}): {rfps:.1f} frames/s; model input "
          f"{cfg.image_size}x{cfg.image_size}")
    print(f"{'envs':>5s} {'online f/s':>11s} {'naive f/s':>10s} {'online/naive':>12s} {'reward/render':>14s}")
    for n in args.envs or [1, 8, 32]:
        frames = rng.integers(0, 256, size=(args.steps + 1, n, args.size, args.size, 3), dtype=np.uint8)
        online = STDRReward(model, num_envs=n)
        online(frames[0])
        t0 = time.perf_counter()
        for t in range(1, args.steps + 1):
            online(frames[t])
        online_fps = n * args.steps / (time.perf_counter() - t0)

        buf = np.repeat(online.resize_frames(frames[0])[:, None], cfg.window, axis=1)  # (n, L, H, W, 3)
        t0 = time.perf_counter()
        with torch.no_grad():
            for t in range(1, args.steps + 1):
                buf = np.concatenate([buf[:, 1:], online.resize_frames(frames[t])[:, None]], axis=1)
                feats = enc(torch.from_numpy(buf.reshape(-1, *buf.shape[2:]))).view(n, cfg.window, -1)
                model.score(feats)
        naive_fps = n * args.steps / (time.perf_counter() - t0)
        print(f"{n:5d} {online_fps:11.1f} {naive_fps:10.1f} {online_fps / naive_fps:12.2f} {rfps / online_fps:14.2f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory: {peak:.0f} MiB; torch threads: {torch.get_num_threads()}; device: {device}; "
          f"window L={cfg.window}, encoder {cfg.encoder}")


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
