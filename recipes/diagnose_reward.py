"""The STDR reward on a trained policy's own rollouts, beside the env's shaped reward: reward hacking
and OOD resets show up here.

    python -m recipes.diagnose_reward runs/button-press-v3/stdr/seed1 --episodes 3
    python -m recipes.diagnose_reward runs/button-press-v3/dense/seed0 --episodes 10   # any run: hacking share

Replays the run's policy (deterministic, evaluation configurations), renders the reward model's
camera and prints per episode: success, length, the share of frames the discriminator puts past
stage 0 and how many of those the VAE gate resets, the share of frames whose (gated) stage is
ahead of the simulator's truth stage, the STDR reward's mean and max (without the success override)
and the env's shaped reward / its scale. A high STDR reward on episodes that neither succeed nor
score on the shaped reward is the reward being exploited. `--reward-checkpoint` scores the same
rollouts with another reward model (e.g. one retrained with the rollouts of recipes.record_policy
as negatives). Writes diagnose_<checkpoint>[_<reward checkpoint name>].json in the run folder.

For any run (every reward type, every reward form) it also reports the hacking share: the policy is
replayed in the run's own training envs (its reward, form, hysteresis and absorbing success, built by
stdr_models.envs.make_vec_env) and the share of the return that was earned in episodes that did not
succeed, sum over failed episodes of max(R, 0) / sum over all episodes of max(R, 0) with R the episode's
undiscounted training return (negative returns, possible under the potential form, count as 0). A
policy that succeeds earns most of its return from the success payment; one that farms the reward
without finishing earns all of it there (share 1). Written to hacking_<checkpoint>.json.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class Args:
    run: Path = Path("runs/button-press-v3/stdr/seed0")  # a recipes.train_ppo run with an STDR reward
    checkpoint: str = "last"  # last | best
    episodes: int = 3
    seed: int = 10_000  # the training-time evaluation configurations
    reward_checkpoint: Path | None = None  # default: the run's own reward model
    device: str = "cpu"
    hacking_episodes: int | None = None  # episodes for the hacking share (default: --episodes)


def hacking_share(run: Path, checkpoint: str = "last", episodes: int = 10, seed: int = 10_000,
                  device: str = "cpu") -> dict:
    """The share of the run's training return earned without success, on `episodes` replays of its
    deterministic policy (seeds seed + i) in its own training envs (same reward, form, absorbing success)."""
    from recipes.record_policy import load_policy
    from recipes.train_ppo import load_args, resolve_args
    from stdr_models.envs import EnvSpec, make_vec_env

    args = resolve_args(load_args(run))
    act = load_policy(run, checkpoint)
    venv, _ = make_vec_env(EnvSpec(args.env, args.task, args.horizon), args.reward, n_envs=1, seed=seed,
                           checkpoint=args.reward_checkpoint, device=device, gamma=args.gamma,
                           success_reward=args.success_reward, render_size=args.render_size, vec="dummy",
                           reward_form=args.reward_form, reward_cap=args.reward_cap,
                           stage_hysteresis=args.stage_hysteresis)
    rows = []
    try:
        for i in range(episodes):
            venv.seed(seed + i)
            obs = venv.reset()
            ret, length, done = 0.0, 0, False
            while not done:
                obs, r, dones, infos = venv.step(act(obs[0])[None])
                ret, length, done = ret + float(r[0]), length + 1, bool(dones[0])
            rows.append({"episode": i, "success": bool(infos[0].get("is_success", False)), "return": ret,
                         "length": length})
    finally:
        venv.close()
    pos = np.array([max(r["return"], 0.0) for r in rows])
    failed = np.array([not r["success"] for r in rows])
    total = float(pos.sum())
    return {"run": str(run), "checkpoint": checkpoint, "reward": args.reward, "reward_form": args.reward_form,
            "stage_hysteresis": args.stage_hysteresis, "episodes": episodes,
            "success_rate": float(np.mean(~failed)) if rows else float("nan"),
            "return_without_success": float(pos[failed].sum()), "return_total": total,
            "hacking_share": float(pos[failed].sum() / total) if total > 0 else 0.0, "per_episode": rows}


def diagnose(run: Path, checkpoint: str = "last", episodes: int = 3, seed: int = 10_000,
             device: str = "cpu", reward_checkpoint: Path | None = None) -> list[dict]:
    from stable_baselines3 import PPO

    from recipes.train_ppo import load_args
    from stdr_models.envs import STDR_VARIANTS, EnvSpec, load_stdr_reward
    from stdr_models.wrappers import FRAME_KEY, CameraFrameWrapper

    args = load_args(run)
    if args.reward not in STDR_VARIANTS or args.reward_checkpoint is None:
        raise SystemExit(f"{run}: a {args.reward} run; diagnose_reward looks at STDR rewards")
    model = PPO.load(run / f"{checkpoint}.zip", device=device)
    with (run / f"{checkpoint}_vecnormalize.pkl").open("rb") as f:
        norm = pickle.load(f)
    reward = load_stdr_reward(args.reward, reward_checkpoint or args.reward_checkpoint, device=device)
    base = EnvSpec(args.env, args.task, args.horizon).make(truth=True)
    scale = float(getattr(base, "reward_scale", 1.0))
    env = CameraFrameWrapper(base, reward.config.camera, args.render_size or reward.image_size)
    out = []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        reward.reset()
        reward.prime([0], info[FRAME_KEY][None])
        raw, gated, truth, stdr, shaped, success, done = [], [], [], [], [], False, False
        while not done:
            action, _ = model.predict(norm.normalize_obs(obs).astype(np.float32), deterministic=True)
            obs, r, terminated, truncated, info = env.step(action)
            stdr.append(float(reward(info[FRAME_KEY][None])[0]))
            raw.append(int(reward.last.raw_stage[0]))
            gated.append(int(reward.last.stage[0]))
            truth.append(int(info.get("truth_stage", -1)))
            shaped.append(r / scale)
            success, done = success or bool(info["is_success"]), terminated or truncated
        raw_a, gated_a = np.array(raw), np.array(gated)
        out.append({"episode": i, "success": success, "length": len(raw),
                    "past_stage0": float((raw_a > 0).mean()),
                    "reset_by_vae": float(((raw_a > 0) & (gated_a == 0)).mean()),
                    "ahead_of_truth": float((gated_a > np.array(truth)).mean()),
                    "stdr_mean": float(np.mean(stdr)), "stdr_max": float(np.max(stdr)),
                    "shaped_mean": float(np.mean(shaped)), "shaped_max": float(np.max(shaped))})
    env.close()
    return out


def main(argv=None) -> list[dict]:
    import sys

    from stdr_data.dataclass_cli import parse_dataclass

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--run", *argv]
    args = parse_dataclass(Args, argv, __doc__)
    from recipes.train_ppo import load_args
    from stdr_models.envs import STDR_VARIANTS

    hack = hacking_share(args.run, args.checkpoint, args.hacking_episodes or args.episodes, args.seed, args.device)
    print(f"hacking share ({hack['reward']}, form {hack['reward_form']}, {hack['episodes']} episodes, success "
          f"{hack['success_rate']:.2f}): {hack['hacking_share']:.3f} of the return "
          f"({hack['return_without_success']:.1f} of {hack['return_total']:.1f}) earned without success")
    (args.run / f"hacking_{args.checkpoint}.json").write_text(json.dumps(hack, indent=2) + "\n")
    if load_args(args.run).reward not in STDR_VARIANTS:
        return [hack]
    rows = diagnose(args.run, args.checkpoint, args.episodes, args.seed, args.device, args.reward_checkpoint)
    for r in rows:
        print(f"episode {r['episode']}: success {r['success']}, {r['length']} steps, past stage 0 "
              f"{r['past_stage0']:.2f} (VAE reset {r['reset_by_vae']:.2f}), ahead of truth {r['ahead_of_truth']:.2f}, "
              f"STDR mean {r['stdr_mean']:.3f} "
              f"max {r['stdr_max']:.3f} | shaped/scale mean {r['shaped_mean']:.3f} max {r['shaped_max']:.3f}")
    suffix = f"_{args.reward_checkpoint.name}" if args.reward_checkpoint else ""
    (args.run / f"diagnose_{args.checkpoint}{suffix}.json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
