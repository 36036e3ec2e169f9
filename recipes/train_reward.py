"""Train an STDR reward model on a dataset's expert demos (and its random rollouts as negatives).

    python -m recipes.train_reward --dataset data/pick-place --out checkpoints/pick-place
    python -m recipes.train_reward --dataset data/pick-place --labels truth   # oracle labels, no annotation
    python -m recipes.train_reward --dataset data/pick-place --negatives data/pp-policy   # + hard negatives

`--negatives` adds datasets whose unsuccessful episodes count as negatives beside the dataset's own
random rollouts (e.g. a policy's reward-hacking rollouts, recipes.record_policy): stage 0 for the
discriminator, out of distribution for the VAE. They must show the same camera at the same size.

Writes a LeRobot-format checkpoint (config.json + model.safetensors) plus train_report.json.
Frames are encoded once (cached, see stdr_models.features); training runs on the features.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch


@dataclass
class Args:
    dataset: Path = Path("data/pick-place")  # LeRobot dataset with stage labels
    negatives: list[Path] = field(default_factory=list)  # more datasets whose failed episodes are negatives
    out: Path = Path("checkpoints/stdr")  # checkpoint folder (refused if it exists, see --overwrite)
    labels: str = "active"  # "active": the active annotation; "truth": simulator truth; or an annotation's name
    camera: str | None = None  # default: the dataset's first camera
    encoder: str = "efficientnet-lite0"
    random_encoder: bool = False  # explicit opt-in to a randomly initialised trunk
    image_size: int | None = None  # default: the dataset's image size
    window: int = 16
    epochs: int = 30
    steps: int | None = None  # overrides epochs
    batch_size: int = 64
    learning_rate: float = 1e-3
    rank_pairs: str = "segment"  # L_rank pairs from the whole stage segment, or "clip" (the old 8-frame clips)
    consistency: bool = True  # encode a bank of weak/strong augmented views for L_cons (5x encoding)
    use_stage: bool = True
    use_progress: bool = True
    use_grasp_gate: bool = True
    use_ood_gates: bool = True
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False
    cache_dir: Path | None = None

    def __post_init__(self) -> None:
        """Out-of-range values are errors, never read as "unset" (`--epochs 0` used to train 1 step)."""
        for flag, value in (("--epochs", self.epochs), ("--window", self.window), ("--batch-size", self.batch_size)):
            if value < 1:
                raise ValueError(f"{flag} must be >= 1, got {value}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be >= 1 (or left out to use --epochs), got {self.steps}")
        if not self.learning_rate > 0:
            raise ValueError(f"--learning-rate must be > 0, got {self.learning_rate}")
        if self.image_size is not None and not 16 <= self.image_size <= 1024:
            raise ValueError(f"--image-size must be in [16, 1024] pixels (or left out for the dataset's), "
                             f"got {self.image_size}")


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def load_negatives(path: Path, camera: str, size: int, encoder: str, pretrained: bool, device: str,
                   cache_dir: Path | None, profile: str = "full") -> list:
    """The unsuccessful episodes of `path` as negatives (features of `camera` at `size`)."""
    import dataclasses

    from stdr_data.info import dataset_summary
    from stdr_data.render import check_same_profile, dataset_render_profile
    from stdr_models.features import load_episodes

    check_same_profile(dataset_render_profile(path), f"--negatives {path}", profile, "the training dataset")
    cams = dataset_summary(path)["cameras"]
    if camera not in cams:
        raise SystemExit(f"--negatives {path}: no camera {camera!r} (the training dataset's); it has {', '.join(cams)}")
    if int(cams[camera][0]) != size:
        raise SystemExit(f"--negatives {path}: camera {camera!r} is {cams[camera][0]}px, the model trains on {size}px")
    episodes = load_episodes(path, encoder=encoder, pretrained=pretrained, image_size=size, camera=camera,
                             labels="none", device=device, cache_dir=cache_dir)
    failed = [dataclasses.replace(e, kind="failure" if e.kind == "expert" else e.kind)
              for e in episodes if not e.success.any()]
    if not failed:
        raise SystemExit(f"--negatives {path}: every episode succeeds; nothing to use as a negative")
    return failed


def resolve_grasp_stage(root: Path, meta: dict, names: list[str], labels: str) -> int | None:
    """The grasp gate's stage for these labels, printed with where it came from. Annotator stages
    map onto the task's by index when K agrees (labels are monotone from stage 0, so stage i is the
    task's stage i), whatever their names; otherwise the annotator's own grasp stage (the proprio
    annotators take it from the gripper's close event). The gate is off, and said to be, when no
    grasp stage is known or the dataset has no grasp labels."""
    from stdr_data import contract as C
    from stdr_data.annotate.apply import has_feature

    task_names = meta.get("stage_names") or []
    active = meta.get("active_labels", {})
    if labels == "truth" or (task_names and len(names) == len(task_names)):
        stage, source = meta.get("grasp_stage"), "the task's definition"
    else:
        stage, source = active.get("grasp_stage"), f"the {active.get('annotator')} annotation"
    if stage is None:
        print(f"grasp gate: off ({root}: no grasp stage in {source})")
        return None
    if not (has_feature(root, C.GRASP) or has_feature(root, C.TRUTH_GRASP)):
        print(f"grasp gate: off ({root} has no grasp labels: no '{C.GRASP}' or '{C.TRUTH_GRASP}' column)")
        return None
    grasp_from = (active.get("grasp_source", C.TRUTH_GRASP) if has_feature(root, C.GRASP)
                  and not (labels == "truth" and has_feature(root, C.TRUTH_GRASP)) else C.TRUTH_GRASP)
    print(f"grasp gate: on, stage {stage} ({names[stage]}, from {source}; grasp labels from {grasp_from})")
    return int(stage)


def build_config(args: Args, device: str):
    """The STDRConfig for `args.dataset` (its camera, size, label names, grasp stage): (cfg, camera, size)."""
    from stdr_data import contract as C
    from stdr_data.annotate.apply import resolve_labels
    from stdr_data.info import dataset_summary
    from stdr_models.configuration_stdr import STDRConfig
    from stdr_models.encoders import FrozenEncoder
    from stdr_models.features import dataset_fingerprint

    summary = dataset_summary(args.dataset)
    meta = json.loads((args.dataset / "meta" / C.STDR_META_FILE).read_text())
    camera = args.camera or next(iter(summary["cameras"]))
    if camera not in summary["cameras"]:
        raise SystemExit(f"{args.dataset} has no camera {camera!r}: {', '.join(summary['cameras'])}")
    size = args.image_size or summary["cameras"][camera][0]
    choice = resolve_labels(args.dataset, args.labels)  # the same resolver load_episodes uses
    names, label_source = choice.stage_names, choice.source
    grasp_stage = resolve_grasp_stage(args.dataset, meta, list(names), args.labels)
    dim = FrozenEncoder(args.encoder, pretrained=not args.random_encoder).spec.dim
    cfg = STDRConfig(encoder=args.encoder, encoder_pretrained=not args.random_encoder, camera=camera,
                     image_size=size, window=args.window, stage_names=list(names), grasp_stage=grasp_stage,
                     feature_dim=dim, use_stage=args.use_stage, use_progress=args.use_progress,
                     use_grasp_gate=args.use_grasp_gate, use_ood_gates=args.use_ood_gates,
                     dataset_fingerprint=dataset_fingerprint(args.dataset), label_source=label_source,
                     render_profile=meta.get("render_profile", "full"),
                     learning_rate=args.learning_rate, epochs=args.epochs, batch_size=args.batch_size, seed=args.seed,
                     rank_pairs=args.rank_pairs,
                     device=device)
    return cfg, camera, size


def main(argv=None) -> Path:
    from stdr_data.dataclass_cli import parse_dataclass

    return train(parse_dataclass(Args, argv, __doc__))


def train(args: Args, extra_negatives: list | None = None, extra_sources: dict | None = None) -> Path:
    """The recipe on parsed arguments. `extra_negatives`: episodes already loaded (load_negatives) to add
    beside those of `args.negatives`, e.g. a selection of them (recipes.refine_reward), recorded in the
    report with `extra_sources` (path -> fingerprint)."""
    from stdr_models.features import VIEWS, dataset_fingerprint, load_episodes
    from stdr_models.training import train_stdr

    device = resolve_device(args.device)
    if args.out.exists() and any(args.out.iterdir()) and not args.overwrite:
        raise SystemExit(f"{args.out} exists: pass --overwrite to replace it")
    cfg, camera, size = build_config(args, device)
    t0 = time.perf_counter()
    views = VIEWS if args.consistency else ("plain",)
    episodes = load_episodes(args.dataset, encoder=args.encoder, pretrained=not args.random_encoder,
                             image_size=size, camera=camera, labels=args.labels, views=views, device=device,
                             cache_dir=args.cache_dir)
    extra = [e for path in args.negatives
             for e in load_negatives(path, camera, size, args.encoder, not args.random_encoder, device, args.cache_dir,
                                     cfg.render_profile)]
    extra += list(extra_negatives or [])
    t1 = time.perf_counter()
    model, report = train_stdr(cfg, episodes + extra, device=device, steps=args.steps)
    t2 = time.perf_counter()
    model.save_pretrained(args.out)
    report |= {"dataset": str(args.dataset), "encode_seconds": t1 - t0,
               "extra_negatives": {str(p): dataset_fingerprint(p) for p in args.negatives} | (extra_sources or {}),
               "extra_negative_episodes": len(extra), "train_seconds": t2 - t1,
               "episodes": len(episodes), "experts": sum(e.kind == "expert" for e in episodes), "device": device}
    (args.out / "train_report.json").write_text(json.dumps(report, indent=2))
    print(f"saved {args.out} (delta={report['delta']:.3f}, database {report['database_size']} frames, "
          f"encode {t1 - t0:.0f}s, train {t2 - t1:.0f}s)")
    return args.out


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
