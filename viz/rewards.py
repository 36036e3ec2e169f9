"""Rerun view of a reward model on one episode: frames beside the predicted stage (with truth),
the progress and the reward."""

from __future__ import annotations

from pathlib import Path

from viz.stages import log_episode


def log_rewards(root: Path, checkpoint: Path, episode: int = 0, save: Path | None = None, spawn: bool = False,
                device: str = "auto") -> Path | None:
    from recipes.eval_reward import score_episodes
    from stdr_models.features import load_episodes
    from stdr_models.online import STDRReward, resolve_device

    device = resolve_device(device)
    model = STDRReward.from_pretrained(checkpoint, device=device).model
    cfg = model.config
    eps = [e for e in load_episodes(root, encoder=cfg.encoder, pretrained=cfg.encoder_pretrained,
                                    image_size=cfg.image_size, camera=cfg.camera, labels="none", device=device,
                                    progress=False) if e.episode == episode]
    if not eps:
        raise ValueError(f"{root}: no episode {episode}")
    s = score_episodes(model, eps, device)[episode]
    stage = {"predicted": s["stage"], "discriminator": s["raw_stage"]}
    if eps[0].truth_stage is not None:
        stage["truth"] = eps[0].truth_stage
    panels = {"stage": stage, "progress": {"progress": s["progress"], "grasp_prob": s["grasp_prob"]},
              "reward": {"reward": s["reward"], "with_success": s["reward_with_success"]}}
    return log_episode(root, episode, panels, app_id="stdr-rewards", save=save, spawn=spawn)
