"""Frames/s of the frozen trunk, torch vs ONNX Runtime, per input size and batch, side by side in one
run, and the largest feature difference between the two.

    python -m recipes.bench_encoder --sizes 64 96 128 --batches 1 4 16 --threads 1

Both runtimes encode the same rendered MetaWorld frames, interleaved round by round so that load
from other jobs hits them alike; figures are medians over rounds. `--threads`: intra-op threads of
each runtime (1 is what an env worker gets).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Args:
    encoder: str = "efficientnet-lite0"
    sizes: list[int] = field(default_factory=lambda: [64, 96, 128])
    batches: list[int] = field(default_factory=lambda: [1, 4, 16])
    threads: int = 1
    rounds: int = 5
    frames: int = 32  # frames encoded per round and setting
    task: str = "button-press-v3"
    out: Path | None = None


def frames_for(task: str, size: int, n: int) -> np.ndarray:
    from stdr_data.render import CameraRenderer
    from stdr_data.sources.metaworld import MetaWorldTaskEnv

    env = MetaWorldTaskEnv(task)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    base = env.unwrapped
    out = []
    with CameraRenderer(base.model, ["corner"], size, size) as r:
        for _ in range(n):
            env.step(rng.uniform(-1, 1, 4))
            out.append(r.render(base.data)["corner"])
    env.close()
    return np.stack(out)


def main(argv=None) -> dict:
    import torch

    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.encoders import FrozenEncoder, OnnxEncoder

    args = parse_dataclass(Args, argv, __doc__)
    torch.set_num_threads(args.threads)
    torch_enc = FrozenEncoder(args.encoder)
    lines = [f"# {args.encoder}, {args.threads} thread(s): frames/s (median of {args.rounds} rounds), "
             "max abs feature difference onnx vs torch",
             f"{'size':>5} {'batch':>5} {'torch f/s':>10} {'onnx f/s':>10} {'onnx/torch':>10} {'max |diff|':>11}"]
    result = {}
    for size in args.sizes:
        frames = frames_for(args.task, size, args.frames)
        onnx = OnnxEncoder(args.encoder, image_size=size, threads=args.threads)
        ref = torch_enc(torch.from_numpy(frames)).numpy()
        diff = float(np.abs(onnx(frames) - ref).max())
        for batch in args.batches:
            runs = {"torch": lambda x: torch_enc(torch.from_numpy(x)), "onnx": onnx}
            fps = {k: [] for k in runs}
            for fn in runs.values():  # warm-up
                fn(frames[:batch])
            for _ in range(args.rounds):
                for name, fn in runs.items():
                    t0 = time.perf_counter()
                    for i in range(0, args.frames - batch + 1, batch):
                        fn(frames[i: i + batch])
                    n = (args.frames // batch) * batch
                    fps[name].append(n / (time.perf_counter() - t0))
            t, o = float(np.median(fps["torch"])), float(np.median(fps["onnx"]))
            result[size, batch] = {"torch": t, "onnx": o, "max_abs_diff": diff}
            lines.append(f"{size:>5} {batch:>5} {t:10.1f} {o:10.1f} {o / t:10.2f} {diff:11.2e}")
            print(lines[-1], flush=True)
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
