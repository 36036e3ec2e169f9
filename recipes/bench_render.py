"""ms/frame of the corner camera under each render profile and image size, side by side in one run,
plus a contact sheet of the same states under both profiles.

    python -m recipes.bench_render --task button-press-v3 --sizes 64 96 128 --sheet results/render_profiles.png
    python -m recipes.bench_render --reductions 0.75 0.9 0.95     # the fast profile's decimation, swept

Every setting renders the same recorded states (one random rollout), interleaved round by round so
that load from other jobs hits them alike; the figure is the median over rounds of the mean ms/frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Args:
    task: str = "button-press-v3"
    camera: str = "corner"
    sizes: list[int] = field(default_factory=lambda: [64, 96, 128])
    reductions: list[float] = field(default_factory=list)  # fast-profile decimations to sweep (default: the profile's)
    frames: int = 50  # states per round
    rounds: int = 5
    seed: int = 0
    sheet: Path | None = None  # PNG contact sheet: full (top) vs fast (bottom) at the largest size


def record_states(task: str, frames: int, seed: int):
    """(env, list of MjData snapshots) along one random rollout."""
    import copy

    from stdr_data.sources.metaworld import MetaWorldTaskEnv

    env = MetaWorldTaskEnv(task)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    base = env.unwrapped
    states = []
    for _ in range(frames):
        env.step(rng.uniform(-1, 1, size=env.action_space.shape))
        states.append(copy.copy(base.data))
    return env, states


def main(argv=None) -> dict:
    import stdr_data  # noqa: F401  (headless GL)
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.render import FAST_REDUCTION, CameraRenderer

    args = parse_dataclass(Args, argv, __doc__)
    env, states = record_states(args.task, args.frames, args.seed)
    base = env.unwrapped
    model = base.model
    reductions = args.reductions or [FAST_REDUCTION]
    settings = {"full": None, **{(f"fast {r:g}" if args.reductions else "fast"): r for r in reductions}}
    renderers = {}
    for name, r in settings.items():
        for size in args.sizes:
            renderers[name, size] = (CameraRenderer(model, [args.camera], size, size) if r is None else
                                     CameraRenderer(model, [args.camera], size, size, profile="fast",
                                                    xml_path=base.fullpath, reduction=r))
    copies = {name: renderers[name, args.sizes[0]].copy for name in settings}
    times: dict[tuple, list[float]] = {k: [] for k in renderers}
    for _ in range(args.rounds):
        for key, rend in renderers.items():
            t0 = time.perf_counter()
            for d in states:
                rend.render(d)
            times[key].append((time.perf_counter() - t0) * 1000 / len(states))
    faces = {name: (c.faces_after if c else int(model.mesh_facenum.sum())) for name, c in copies.items()}
    print(f"# {args.task}, camera {args.camera}: ms/frame (median of {args.rounds} rounds x {args.frames} frames)")
    print(f"{'profile':>12} {'mesh faces':>10} " + " ".join(f"{s:>4}px" for s in args.sizes)
          + "   " + " ".join(f"full/x@{s}" for s in args.sizes))
    result = {}
    for name in copies:
        ms = [float(np.median(times[name, s])) for s in args.sizes]
        ratio = [float(np.median(times["full", s])) / m for s, m in zip(args.sizes, ms, strict=True)]
        result[name] = dict(zip(args.sizes, ms, strict=True))
        print(f"{name:>12} {faces[name]:>10} " + " ".join(f"{m:6.2f}" for m in ms) + "   "
              + " ".join(f"{r:9.2f}" for r in ratio))
    if args.sheet is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        size = max(args.sizes)
        picks = np.linspace(0, len(states) - 1, 6).astype(int)
        rows = list(copies)
        fig, axes = plt.subplots(len(rows), len(picks), figsize=(2 * len(picks), 2.1 * len(rows)))
        for i, name in enumerate(rows):
            for j, k in enumerate(picks):
                ax = axes[i, j]
                ax.imshow(renderers[name, size].render(states[k])[args.camera])
                ax.set_xticks([])
                ax.set_yticks([])
                if j == 0:
                    ax.set_ylabel(f"{name}\n{faces[name]} faces")
        fig.suptitle(f"{args.task} {args.camera} {size}x{size}: render profiles on the same states")
        fig.tight_layout()
        args.sheet.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.sheet, dpi=80)
        print(f"contact sheet: {args.sheet}")
    for rend in renderers.values():
        rend.close()
    env.close()
    return result


if __name__ == "__main__":
    main()
