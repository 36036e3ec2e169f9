"""Reward vs frame on real videos for STDR, VIP and LIV (the paper's Fig. 4).

    python -m recipes.eval_reward_video --checkpoint checkpoints/droid --videos ../shared/data/droid \\
        --vip checkpoints/vip-droid --liv checkpoints/liv-droid --clips open_00.mp4 open_01.mp4 --out results/real_video

Successful clips (the folder's clips; `--clips` picks the held-out ones, so the reward models can be
trained on the others, or `--checkpoint-per-clip` gives one model per clip trained without it)
are drawn as mean ± std over normalised time; failure clips one by one.
Real failures do not come with the data, so they are built from each successful clip:
- truncated: only its first `--truncate` fraction (the task is never completed);
- reversed: played backwards (the task is undone);
- mismatched (LIV with a text goal only): the clip scored against another clip's instruction.
Rewards are per frame from each method's online API, without any success signal; VIP's is the
value -||φ(o_t) - φ(g)|| (its reward is that value's change). Every method's curves are min-max
normalised over all its clips so the methods share an axis. Writes reward_video.png and
reward_video.json (final normalised reward on successes vs failures and the AUROCs separating them
by it and by the value-order correlation, overall and per kind of failure, per clip; for STDR the
stage flips per clip with and without online hysteresis, m in {1, 3}: `stage_flips`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Args:
    checkpoint: Path | None = None  # STDR checkpoint
    # or a folder of STDR checkpoints named after each clip's stem, each trained without that clip
    # (recipes.real_video_folds): every clip is then scored by the model that never saw it
    checkpoint_per_clip: Path | None = None
    videos: Path = Path("../shared/data/droid")
    index: Path | None = None  # default: <videos>/index.json
    clips: list[str] = field(default_factory=list)  # clip files to evaluate (default: all)
    vip: Path | None = None  # goal-reward checkpoints from recipes.train_goal_reward
    liv: Path | None = None
    truncate: float = 0.5
    out: Path = Path("results/real_video")
    device: str = "auto"


FAILURE_COLOURS = {"truncated": "tab:orange", "reversed": "tab:red", "mismatched": "tab:purple"}


def stdr_features(reward, frames: np.ndarray, batch: int = 64):
    """The clip's frozen-trunk features, encoded once in batches (every curve of the clip reuses them)."""
    import torch

    return torch.cat([reward.encode(frames[i : i + batch]) for i in range(0, len(frames), batch)])


def stdr_curve(reward, feats, stages: list | None = None) -> np.ndarray:
    """Reward per frame through the online API (window history included), from encoded features;
    `stages` (a list) receives the gated stage of every frame."""
    reward.reset()
    reward.prime_features([0], feats[:1])
    out = []
    for f in feats:
        out.append(reward.score_features(f[None])[0])
        if stages is not None:
            stages.append(int(reward.last.stage[0]))
    return np.array(out)


def stage_flip_report(stages: dict[str, list[int]]) -> dict:
    """STDR's stage flips on the successful clips (the full ones), with hysteresis m in {1, 3}."""
    from stdr_models.reward_forms import flip_summary, hysteresis_stages, stage_flips

    return {**flip_summary([np.array(s) for s in stages.values()]),
            "per_clip": {c: {f"m{m}": stage_flips(hysteresis_stages(np.array(s), m)) for m in (1, 3)}
                         | {"frames": len(s)} for c, s in stages.items()}}


def goal_embeddings(reward, frames: np.ndarray, batch: int = 16):
    """φ(o) of every frame of the clip, once (VIP/LIV score frames independently)."""
    import torch

    return torch.cat([reward.model.embed(frames[i : i + batch]) for i in range(0, len(frames), batch)])


def goal_curve(reward, emb, goal=None) -> np.ndarray:
    """VIP: the value -||φ(o) - φ(g)||; LIV: cos(φ(o), φ(g)). Each frame is scored on its own."""
    import torch

    m = reward.model
    g = m.goal if goal is None else goal
    if m.config.method == "vip":
        return (-torch.linalg.norm(emb - g[None], dim=-1)).numpy()
    return torch.nn.functional.cosine_similarity(emb, g[None], dim=-1).numpy()


def text_goal(reward, instruction: str):
    """LIV's goal embedding of a task text."""
    import torch

    m = reward.model
    with torch.no_grad():
        return m.head(m.encoder.encode_text([instruction]))[0]


def spearman(y: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(np.arange(len(y)), y).statistic) if len(y) > 2 and np.ptp(y) > 0 else 0.0


def resample(y: np.ndarray, n: int = 100) -> np.ndarray:
    return np.interp(np.linspace(0, 1, n), np.linspace(0, 1, len(y)), y)


def main(argv=None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from recipes.eval_reward import auroc
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.sources.video import decode, find_clips
    from stdr_models.goal_reward import GoalReward
    from stdr_models.online import STDRReward

    args = parse_dataclass(Args, argv, __doc__)
    clips = find_clips(args.videos, args.index or args.videos / "index.json", None)
    if args.clips:
        unknown = set(args.clips) - {c.path.name for c in clips}
        if unknown:
            raise SystemExit(f"{args.videos}: no clips {sorted(unknown)} in the index")
        clips = [c for c in clips if c.path.name in args.clips]
    methods: dict = {}
    if args.checkpoint and args.checkpoint_per_clip:
        raise SystemExit("give --checkpoint or --checkpoint-per-clip, not both")
    if args.checkpoint:
        methods["STDR"] = STDRReward.from_pretrained(args.checkpoint, device=args.device)
    per_clip: dict[str, Path] = {}
    if args.checkpoint_per_clip:
        per_clip = {c.path.name: args.checkpoint_per_clip / c.path.stem for c in clips}
        missing = [name for name, p in per_clip.items() if not (p / "config.json").exists()]
        if missing:
            raise SystemExit(f"{args.checkpoint_per_clip}: no checkpoint for {', '.join(missing)} "
                             f"(expected <folder>/<clip stem>/config.json)")
        methods["STDR"] = None  # loaded per clip below
    for name, path in (("VIP", args.vip), ("LIV", args.liv)):
        if path:
            methods[name] = GoalReward.from_pretrained(path, device=args.device)
    if not methods:
        raise SystemExit("nothing to evaluate: give --checkpoint and/or --vip / --liv")
    curves: dict[str, dict[str, list]] = {m: {"success": [], "failure": []} for m in methods}
    stdr_stages: dict[str, list[int]] = {}  # clip -> STDR's stage per frame (the full clip)
    for clip in clips:
        if per_clip:
            methods["STDR"] = STDRReward.from_pretrained(per_clip[clip.path.name], device=args.device)
        decoded: dict[int, np.ndarray] = {}  # input size -> the clip's frames, decoded once per size
        for name, reward in methods.items():
            if reward.image_size not in decoded:
                decoded[reward.image_size] = decode(clip.path, reward.image_size)
            frames = decoded[reward.image_size]
            n = len(frames)
            parts = {"": np.arange(n), " truncated": np.arange(max(2, int(n * args.truncate))),
                     " reversed": np.arange(n)[::-1].copy()}
            if name == "STDR":  # the curve depends on the window history: re-run it on the encoded features
                feats = stdr_features(reward, frames)
                stdr_stages[clip.path.name] = []
                scored = {suffix: stdr_curve(reward, feats[idx], stdr_stages[clip.path.name] if not suffix else None)
                          for suffix, idx in parts.items()}
            else:
                emb = goal_embeddings(reward, frames)
                per_frame = goal_curve(reward, emb)
                scored = {suffix: per_frame[idx] for suffix, idx in parts.items()}
            for suffix, y in scored.items():
                curves[name]["failure" if suffix else "success"].append((clip.path.name + suffix, y))
            if name == "LIV" and reward.config.goal == "text" and len(clips) > 1:
                other = next(c for c in clips if c.instruction != clip.instruction)
                curves[name]["failure"].append((f"{clip.path.name} mismatched",
                                                goal_curve(reward, emb, text_goal(reward, other.instruction))))
    summary = {}
    fig, axes = plt.subplots(len(methods), 2, figsize=(10, 3.2 * len(methods)), squeeze=False)
    for row, name in enumerate(methods):
        allv = np.concatenate([y for kind in curves[name].values() for _, y in kind])
        lo, hi = float(allv.min()), float(allv.max())

        def norm(y, lo=lo, hi=hi):
            return (y - lo) / (hi - lo) if hi > lo else np.zeros_like(y)

        succ = np.stack([resample(norm(y)) for _, y in curves[name]["success"]])
        t = np.linspace(0, 1, succ.shape[1])
        ax = axes[row, 0]
        ax.plot(t, succ.mean(0), color="tab:blue")
        ax.fill_between(t, succ.mean(0) - succ.std(0), succ.mean(0) + succ.std(0), color="tab:blue", alpha=0.25)
        ax.set_title(f"{name}: successful clips (n={len(succ)})")
        ax = axes[row, 1]
        failures = curves[name]["failure"]
        by_kind = len(failures) > 8  # too many for a legend entry each: one colour per kind of failure
        seen = set()
        for label, y in failures:
            kind = label.rsplit(" ", 1)[-1]
            style = {"color": FAILURE_COLOURS.get(kind, "tab:gray"), "alpha": 0.6} if by_kind else {}
            ax.plot(np.linspace(0, 1, len(y)), norm(y), lw=1, label=None if by_kind and kind in seen else
                    (kind if by_kind else label), **style)
            seen.add(kind)
        ax.set_title(f"{name}: failure clips (n={len(failures)})")
        ax.legend(fontsize=6)
        for ax in axes[row]:
            ax.set_xlabel("normalised time")
            ax.set_ylabel("normalised reward")
            ax.set_ylim(-0.05, 1.05)
        scores = {label: (float(norm(y)[-1]), spearman(y))  # (final normalised reward, VOC)
                  for kind in ("success", "failure") for label, y in curves[name][kind]}
        succ_final, succ_voc = np.array([scores[c] for c, _ in curves[name]["success"]]).T

        def separation(labels, succ_final=succ_final, succ_voc=succ_voc, scores=scores) -> dict:
            """AUROC of the successes vs these failures by final reward (1.0 = every success ends
            higher) and by value-order correlation (1.0 = every success rises more)."""
            final, voc = np.array([scores[label] for label in labels]).T
            return {"auroc_final": auroc(succ_final, final), "auroc_voc": auroc(succ_voc, voc)}

        fail_labels = [label for label, _ in failures]
        fail_final, fail_voc = np.array([scores[label] for label in fail_labels]).T
        summary[name] = {
            "final_success_mean": float(succ_final.mean()), "final_failure_mean": float(fail_final.mean()),
            "voc_success_mean": float(succ_voc.mean()), "voc_failure_mean": float(fail_voc.mean()),
            **separation(fail_labels),
            "by_failure_kind": {kind: separation([label for label in fail_labels if label.endswith(f" {kind}")])
                                for kind in sorted({label.rsplit(" ", 1)[-1] for label in fail_labels})},
            "clips": [c for c, _ in curves[name]["success"]],
            "per_clip": {label: {"final": final, "voc": voc} for label, (final, voc) in scores.items()},
        }
    if stdr_stages:
        summary["STDR"]["stage_flips"] = stage_flip_report(stdr_stages)
    fig.tight_layout()
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "reward_video.png", dpi=110)
    plt.close(fig)
    (args.out / "reward_video.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out / 'reward_video.png'} and {args.out / 'reward_video.json'}")
    return summary


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
