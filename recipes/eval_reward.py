"""Evaluate an STDR checkpoint on held-out episodes: stage accuracy against truth, progress
value-order correlation (Spearman of reward with time on expert episodes) and AUROC separating
expert from random/failed episodes by mean reward. Prints and saves JSON + a PNG of reward curves.

On scripted near misses (`stdr-data convert metaworld --failures N`), `near_miss_report` adds, per
failure kind: AUROC expert vs that kind by mean and by final reward, the reward the failures reach
in their furthest truth stage (beside the experts' in the same stage), and the hacking exposure:
the share of failure frames the model scores above their truth stage.

    python -m recipes.eval_reward --checkpoint checkpoints/pick-place --dataset data/pick-place-heldout

Stage accuracy is also given with a 2-frame slack at boundaries (MetaWorld runs at 80 fps: 25 ms).
`stage_flips`: how often the (gated) stage changes per episode, as paid online without hysteresis
(m1) and with `--stage-hysteresis 3` (m3), beside the truth's flips on the expert episodes.
VOC and AUROC are computed on the model's own reward (the 1.0-on-success override is left out, so
the success flag cannot carry the score); `reward_with_success` curves are plotted too.
"""

from __future__ import annotations

import json
import sys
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


def near_miss_report(scores: dict, episodes, num_stages: int) -> dict | None:
    """Reward quality on scripted near-miss failures, per failure kind and over all of them (None
    when the data has none). A failure's furthest truth stage is where it got before going wrong;
    `reward_at_furthest_stage` is its highest reward there, `expert_reward_at_that_stage` the
    experts' highest reward in the same stage: a model that pays near misses like experts shows it.
    `frames_above_truth_stage`: predicted stage > truth stage; `frames_reward_above_truth_stage`:
    reward above the truth stage's ceiling (truth + 1) / K."""
    experts = [e for e in episodes if e.kind == "expert"]
    failures = [e for e in episodes if e.kind == "failure" and e.truth_stage is not None]
    if not failures or not experts:
        return None

    def peak_in_stage(e, stage: int) -> float | None:
        frames = e.truth_stage == stage
        return float(scores[e.episode]["reward"][frames].max()) if frames.any() else None

    def summary(group: list) -> dict:
        mean_e = [float(scores[e.episode]["reward"].mean()) for e in experts]
        final_e = [float(scores[e.episode]["reward"][-1]) for e in experts]
        reached, expert_same, above, above_r, frames = [], [], 0, 0, 0
        for e in group:
            r, st = scores[e.episode]["reward"], scores[e.episode]["stage"]
            furthest = int(e.truth_stage.max())
            reached.append(peak_in_stage(e, furthest))
            expert_same += [v for v in (peak_in_stage(x, furthest) for x in experts if x.truth_stage is not None)
                            if v is not None]
            above += int((st > e.truth_stage).sum())
            above_r += int((r > (e.truth_stage + 1) / num_stages + 1e-6).sum())
            frames += len(r)
        return {
            "episodes": len(group),
            "auroc_mean_reward": auroc(mean_e, [float(scores[e.episode]["reward"].mean()) for e in group]),
            "auroc_final_reward": auroc(final_e, [float(scores[e.episode]["reward"][-1]) for e in group]),
            "mean_reward": float(np.mean([scores[e.episode]["reward"].mean() for e in group])),
            "furthest_truth_stage_mean": float(np.mean([e.truth_stage.max() for e in group])),
            "reward_at_furthest_stage": float(np.mean([v for v in reached if v is not None])),
            "expert_reward_at_that_stage": float(np.mean(expert_same)) if expert_same else None,
            "frames_above_truth_stage": above / frames,
            "frames_reward_above_truth_stage": above_r / frames,
        }

    kinds = sorted({e.failure_kind or "unnamed" for e in failures})
    randoms = [e for e in episodes if e.kind == "random"]
    return {"auroc_expert_vs_random": auroc([float(scores[e.episode]["reward"].mean()) for e in experts],
                                            [float(scores[e.episode]["reward"].mean()) for e in randoms]),
            "by_kind": {k: summary([e for e in failures if (e.failure_kind or "unnamed") == k]) for k in kinds},
            "all": summary(failures)}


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


def fit_warnings(cfg, dataset: Path) -> list[str]:
    """Why this checkpoint's figures on `dataset` may mean nothing: another task's stages (AUROC 0.5
    and VOC 0 came out silently), or the very data it was trained on."""
    from stdr_data import contract as C
    from stdr_models.features import dataset_fingerprint

    meta_path = Path(dataset) / "meta" / C.STDR_META_FILE
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    out = []
    names = meta.get("stage_names")
    if names and len(names) != len(cfg.stage_names):
        out.append(f"the checkpoint has K={len(cfg.stage_names)} stages {cfg.stage_names}, {dataset} (task "
                   f"{meta.get('task', '?')}) has K={len(names)} {names}: is it a checkpoint for another task?")
    elif names and cfg.label_source == "truth" and list(names) != list(cfg.stage_names):
        out.append(f"the checkpoint was trained on the stages {cfg.stage_names}, {dataset} (task "
                   f"{meta.get('task', '?')}) defines {names}: is it a checkpoint for another task?")
    if cfg.dataset_fingerprint and cfg.dataset_fingerprint == dataset_fingerprint(dataset):
        out.append(f"{dataset} is the dataset the checkpoint was trained on: these are training figures, not "
                   "held-out ones")
    return out


def main(argv=None) -> dict:
    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_models.features import load_episodes
    from stdr_models.online import STDRReward, resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    device = resolve_device(args.device)
    model = STDRReward.from_pretrained(args.checkpoint, device=device).model
    cfg = model.config
    from stdr_data.render import check_same_profile, dataset_render_profile

    check_same_profile(cfg.render_profile, f"the checkpoint {args.checkpoint}", dataset_render_profile(args.dataset),
                       f"the dataset {args.dataset}")
    warnings = fit_warnings(cfg, args.dataset)
    for w in warnings:
        print(f"WARNING: {w}", file=sys.stderr, flush=True)
    episodes = load_episodes(args.dataset, encoder=cfg.encoder, pretrained=cfg.encoder_pretrained,
                             image_size=cfg.image_size, camera=cfg.camera, labels="none", device=device,
                             cache_dir=args.cache_dir)
    report, scores = evaluate(model, episodes, device)
    near_miss = near_miss_report(scores, episodes, cfg.num_stages)
    if near_miss is not None:
        report["near_miss"] = near_miss
    out = args.out or args.checkpoint / f"eval-{args.dataset.name}"
    out.mkdir(parents=True, exist_ok=True)
    report = {"checkpoint": str(args.checkpoint), "dataset": str(args.dataset), **report, "warnings": warnings}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    plot(scores, episodes, f"{args.dataset.name}: STDR reward", out / "reward_curves.png")
    print(json.dumps(report, indent=2))
    print(f"saved {out / 'report.json'} and {out / 'reward_curves.png'}")
    return report


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
