"""Leave-one-clip-out STDR reward models on a folder of real clips, then the real-video figure over all.

    stdr-data convert video --videos ../shared/data/droid --index ../shared/data/droid/index.json \\
        --out data/droid --size 128
    stdr-data annotate data/droid --annotator changepoint --k 3
    python -m recipes.real_video_folds --dataset data/droid --videos ../shared/data/droid --out results/real_video_loo

With few clips (the shared DROID set has one clip per task and scene), holding out a fixed handful
leaves a test set of four curves; training one model per clip on all the others makes every clip a
held-out success once (and gives three times as many constructed failures), which is the
comparison recipes.eval_reward_video draws. Each fold's checkpoint lands in <out>/folds/<clip stem>/
(written atomically; a fold that is there is reused, so an interrupted run resumes); the figure and
its JSON summary in <out>. The clips' frames are encoded once for all folds (stdr_models.features).
The dataset must be a `stdr-data convert video` dataset of the clips in --videos (it records each
episode's clip), annotated by any annotator; the annotator's labels are per clip, so annotating the
whole dataset once is the same as annotating each fold's training clips.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Args:
    dataset: Path = Path("data/droid")  # `stdr-data convert video` dataset of the clips, annotated
    videos: Path = Path("../shared/data/droid")  # the clips themselves (decoded again for the figure)
    index: Path | None = None  # default: <videos>/index.json
    out: Path = Path("results/real_video_loo")
    clips: list[str] = field(default_factory=list)  # hold out only these (default: every clip in the dataset)
    window: int = 16
    epochs: int = 30
    steps: int | None = None  # overrides epochs
    consistency: bool = True  # weak/strong augmented views for L_cons (3x encoding, once for all folds)
    truncate: float = 0.5  # passed to recipes.eval_reward_video
    seed: int = 0
    device: str = "auto"
    cache_dir: Path | None = None


def train_fold(cfg, episodes: list, held_out: int, out: Path, device: str, steps: int | None) -> dict:
    """Train on every episode but `held_out`, save to `out` atomically; its train report."""
    from stdr_models.training import train_stdr

    train = [e for e in episodes if e.episode != held_out]
    t0 = time.perf_counter()
    model, report = train_stdr(cfg, train, device=device, steps=steps, progress=False)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    report |= {"held_out_episode": held_out, "episodes": len(train), "train_seconds": time.perf_counter() - t0}
    (tmp / "train_report.json").write_text(json.dumps(report, indent=2))
    os.replace(tmp, out)
    return report


def main(argv=None) -> dict:
    from tqdm import tqdm

    from recipes import eval_reward_video
    from recipes.train_reward import Args as TrainArgs
    from recipes.train_reward import build_config, resolve_device
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.episode_columns import read_episode_table
    from stdr_models.features import VIEWS, load_episodes

    args = parse_dataclass(Args, argv, __doc__)
    device = resolve_device(args.device)
    table = read_episode_table(args.dataset)
    if "stdr/source" not in table.columns:
        raise SystemExit(f"{args.dataset}: no stdr/source episode column; make it with `stdr-data convert video`")
    source = {int(ep): str(name) for ep, name in table["stdr/source"].items()}
    unknown = set(args.clips) - set(source.values())
    if unknown:
        raise SystemExit(f"{args.dataset}: no episodes of clips {sorted(unknown)}; it has {sorted(source.values())}")
    held = [ep for ep, name in source.items() if not args.clips or name in args.clips]
    if len(source) < 2:
        raise SystemExit(f"{args.dataset}: {len(source)} clip; leave-one-out needs at least 2")
    cfg, camera, size = build_config(TrainArgs(dataset=args.dataset, window=args.window, epochs=args.epochs,
                                               seed=args.seed), device)
    episodes = load_episodes(args.dataset, encoder=cfg.encoder, pretrained=cfg.encoder_pretrained, image_size=size,
                             camera=camera, views=VIEWS if args.consistency else ("plain",), device=device,
                             cache_dir=args.cache_dir)
    folds = args.out / "folds"
    folds.mkdir(parents=True, exist_ok=True)
    for ep in tqdm(held, desc="folds", unit="fold"):
        path = folds / Path(source[ep]).stem
        if (path / "config.json").exists():
            continue
        report = train_fold(cfg, episodes, ep, path, device, args.steps)
        tqdm.write(f"fold {source[ep]}: {report['episodes']} clips, {report['train_seconds']:.0f}s")
    return eval_reward_video.main([
        "--checkpoint-per-clip", str(folds), "--videos", str(args.videos), "--clips", *[source[ep] for ep in held],
        "--truncate", str(args.truncate), "--out", str(args.out), "--device", device,
        *(["--index", str(args.index)] if args.index else []),
    ])


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
