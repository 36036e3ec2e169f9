"""Evaluate an STDR checkpoint on held-out episodes: stage accuracy against truth, progress
value-order correlation (Spearman of reward with time on expert episodes) and AUROC separating
expert from random/failed episodes by mean reward. Prints and saves JSON + a PNG of reward curves.

    python -m recipes.eval_reward --checkpoint checkpoints/pick-place --dataset data/pick-place-heldout

Stage accuracy is also given with a 2-frame slack at boundaries (MetaWorld runs at 80 fps: 25 ms).
`stage_flips`: how often the (gated) stage changes per episode, as paid online without hysteresis
(m1) and with `--stage-hysteresis 3` (m3), beside the truth's flips on the expert episodes.
VOC and AUROC are computed on the model's own reward (the 1.0-on-success override is left out, so
the success flag cannot carry the score); `reward_with_success` curves are plotted too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class Args:
    checkpoint: Path = Path("checkpoints/stdr")
    dataset: Path = Path("data/heldout")  # episodes from other seeds than the training set
    out: Path | None = None  # default: <checkpoint>/eval-<dataset name>
    device: str = "auto"
    cache_dir: Path | None = None


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties counted half."""
    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).mean()
    ties = (pos[:, None] == neg[None, :]).mean()
    return float(greater + 0.5 * ties)


def within(pred: np.ndarray, truth: np.ndarray, frames: int) -> np.ndarray:
    """Per frame: does the prediction match the truth at some frame at most `frames` away? (boundary slack)"""
    n = len(truth)
    ok = np.zeros(n, dtype=bool)
    for shift in range(-frames, frames + 1):
        idx = np.clip(np.arange(n) + shift, 0, n - 1)
        ok |= pred == truth[idx]
    return ok


@torch.no_grad()
def score_episodes(model, episodes, device: str) -> dict[int, dict[str, np.ndarray]]:
    from stdr_models.features import windows

    out = {}
    for ep in episodes:
        w = torch.from_numpy(windows(ep.feats["plain"], model.config.window)).to(device)
        o = model.score(w)
        out[ep.episode] = {"reward": o.reward.cpu().numpy(), "stage": o.stage.cpu().numpy(),
                           "raw_stage": o.raw_stage.cpu().numpy(), "progress": o.progress.cpu().numpy(),
                           "vae_error": o.vae_error.cpu().numpy(), "grasp_prob": o.grasp_prob.cpu().numpy(),
                           "reward_with_success": np.where(ep.success, 1.0, o.reward.cpu().numpy())}
    return out


def evaluate(model, episodes, device: str) -> tuple[dict, dict]:
    from scipy.stats import spearmanr

    scores = score_episodes(model, episodes, device)
    experts = [e for e in episodes if e.kind == "expert"]
    others = [e for e in episodes if e.kind != "expert"]
    cfg = model.config
    scored = [e for e in experts
              if e.truth_stage is not None and cfg.use_stage and e.truth_stage.max() < cfg.num_stages]
    acc = [float(np.mean(scores[e.episode]["stage"] == e.truth_stage)) for e in scored]
    tol = [float(np.mean(within(scores[e.episode]["stage"], e.truth_stage, 2))) for e in scored]
    voc = []
    for e in experts:
        r = scores[e.episode]["reward"]
        voc.append(float(spearmanr(r, np.arange(len(r))).statistic) if np.ptp(r) > 0 else 0.0)
    mean_r = {e.episode: float(scores[e.episode]["reward"].mean()) for e in episodes}
    report = {
        "episodes": len(episodes), "experts": len(experts), "negatives": len(others),
        "stage_accuracy": float(np.mean(acc)) if acc else None,
        "stage_accuracy_within_2_frames": float(np.mean(tol)) if tol else None,
        "voc": float(np.mean(voc)) if voc else None,
        "voc_min": float(np.min(voc)) if voc else None,
        "auroc_expert_vs_negative": auroc([mean_r[e.episode] for e in experts], [mean_r[e.episode] for e in others]),
        "mean_reward_expert": float(np.mean([mean_r[e.episode] for e in experts])) if experts else None,
        "mean_reward_negative": float(np.mean([mean_r[e.episode] for e in others])) if others else None,
        "ood_reset_rate_expert": float(np.mean(np.concatenate([scores[e.episode]["vae_error"] > cfg.delta
                                                               for e in experts]))) if experts else None,
    }
    report["stage_flips"] = stage_flip_report(scores, episodes)
    return report, scores


def stage_flip_report(scores: dict, episodes) -> dict:
    """Stage flips per episode (and per frame) with hysteresis m in {1, 3}, experts and the others apart;
    the experts' truth flips for reference (a clean expert changes stage K - 1 times)."""
    from stdr_models.reward_forms import flip_summary, stage_flips

    experts = [e for e in episodes if e.kind == "expert"]
    others = [e for e in episodes if e.kind != "expert"]
    truth = [stage_flips(e.truth_stage) for e in experts if e.truth_stage is not None]
    return {"expert": flip_summary([scores[e.episode]["stage"] for e in experts]),
            "negative": flip_summary([scores[e.episode]["stage"] for e in others]),
            "expert_truth_flips_per_episode": float(np.mean(truth)) if truth else None}


def plot(scores: dict, episodes, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    grid = np.linspace(0, 1, 100)
    experts = [e for e in episodes if e.kind == "expert"]
    curves = np.stack([np.interp(grid, np.linspace(0, 1, len(scores[e.episode]["reward"])),
                                 scores[e.episode]["reward"]) for e in experts]) if experts else None
    if curves is not None:
        m, s = curves.mean(0), curves.std(0)
        axes[0].plot(grid, m, label="STDR reward (mean)")
        axes[0].fill_between(grid, m - s, m + s, alpha=0.3)
    axes[0].set(title="expert episodes (time normalised)", xlabel="episode progress", ylabel="reward")
    for e in episodes:
        if e.kind != "expert":
            axes[1].plot(scores[e.episode]["reward"], alpha=0.7)
    axes[1].set(title="random / failed episodes", xlabel="frame")
    for ax in axes:
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.features import load_episodes
    from stdr_models.online import STDRReward, resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    device = resolve_device(args.device)
    model = STDRReward.from_pretrained(args.checkpoint, device=device).model
    cfg = model.config
    episodes = load_episodes(args.dataset, encoder=cfg.encoder, pretrained=cfg.encoder_pretrained,
                             image_size=cfg.image_size, camera=cfg.camera, labels="none", device=device,
                             cache_dir=args.cache_dir)
    report, scores = evaluate(model, episodes, device)
    out = args.out or args.checkpoint / f"eval-{args.dataset.name}"
    out.mkdir(parents=True, exist_ok=True)
    report = {"checkpoint": str(args.checkpoint), "dataset": str(args.dataset), **report}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    plot(scores, episodes, f"{args.dataset.name}: STDR reward", out / "reward_curves.png")
    print(json.dumps(report, indent=2))
    print(f"saved {out / 'report.json'} and {out / 'reward_curves.png'}")
    return report


if __name__ == "__main__":
    main()
