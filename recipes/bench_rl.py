"""Env-steps/s of PPO with reward=dense vs STDR reward models, each combination side by side in one
run, with where the time goes.

    python -m recipes.bench_rl --task button-press-v3 \
        --reward-checkpoints ckpt/button-press-v3 ckpt/button-press-v3-fast-64 --runtimes torch onnx \
        --placements workers main --n-envs 4
    python -m recipes.bench_rl --reward-checkpoints ckpt/bp:torch:workers ckpt/bp-fast-64:onnx:main   # chosen runs

The dense run and every (checkpoint x encoder runtime x placement) combination train PPO with the
same settings (recipes.train_ppo's) on the same envs; the render profile and image size come from
each checkpoint. `workers`: each SubprocVecEnv worker renders and encodes its frame (the encoder
runs in parallel across workers); `main`: the workers send frames and the main process encodes the
batch of all envs in one call. Each run's first PPO iteration is warm-up (start-up, exports, first
frames) and is not counted; the figures are over the `--iterations` that follow.

Breakdown, in ms per env step: main-process wall (total = rollout + PPO update), of which `venv wait`
(waiting for the env workers), `main encode`, `heads` (the STDR heads), `update` (PPO's gradient
steps) and `policy+other` (the policy's forward pass, SB3's buffers, the rest); worker seconds
summed over workers (core-ms per env step): `physics` (the env's step), `render`, `encode`; and
`sync` = venv wait minus the mean worker's busy time per step, i.e. the inter-process transfer and
waiting for the slowest worker / a free core. Goal (issue 15): STDR <= 4x the dense run's time per
step and >= 150 STDR env-steps/s with 4 envs on 2 cores.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Args:
    task: str = "button-press-v3"
    reward_checkpoints: list[Path] = field(default_factory=lambda: [Path("checkpoints/button-press")])
    runtimes: list[str] = field(default_factory=lambda: ["onnx"])  # encoder runtimes: torch | onnx | auto
    placements: list[str] = field(default_factory=lambda: ["workers"])  # where frames are encoded: workers | main
    n_envs: int = 4
    n_steps: int = 256  # rollout length per env (one PPO iteration = n_envs * n_steps env steps)
    iterations: int = 2  # measured PPO iterations per run (after one warm-up iteration)
    torch_threads: int = 1
    device: str = "auto"
    seed: int = 0
    out: Path | None = None  # also write the table here (text)


def run_one(args: Args, reward: str, checkpoint: Path | None, runtime: str, placement: str) -> dict:
    """One PPO run; returns env-steps/s and the breakdown (ms per env step) over the measured iterations."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from recipes.train_ppo import Args as PPOArgs
    from stdr_models.envs import EnvSpec, make_vec_env
    from stdr_models.online import resolve_device
    from stdr_models.wrappers import TIMINGS, VecWaitTimer

    ppo = PPOArgs(task=args.task, reward=reward)
    torch.set_num_threads(args.torch_threads)
    device = resolve_device(args.device)
    spec = EnvSpec("metaworld", args.task, 200)
    venv, stdr = make_vec_env(spec, reward, n_envs=args.n_envs, seed=args.seed, checkpoint=checkpoint,
                              device=device, gamma=ppo.gamma, encode_in_workers=placement == "workers",
                              encoder_runtime=runtime, timings=True)
    wait = venv
    while not isinstance(wait, VecWaitTimer):
        wait = wait.venv
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=ppo.gamma)
    policy_kwargs = {"net_arch": {"pi": ppo.net_arch, "vf": ppo.net_arch}, "activation_fn": torch.nn.Tanh,
                     "log_std_init": ppo.log_std_init}
    model = PPO("MlpPolicy", venv, learning_rate=ppo.learning_rate, n_steps=args.n_steps,
                batch_size=min(ppo.batch_size, args.n_steps * args.n_envs), n_epochs=ppo.n_epochs, gamma=ppo.gamma,
                gae_lambda=ppo.gae_lambda, clip_range=ppo.clip_range, ent_coef=ppo.ent_coef, vf_coef=ppo.vf_coef,
                max_grad_norm=ppo.max_grad_norm, policy_kwargs=policy_kwargs, seed=args.seed, device=device, verbose=0)

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollouts = 0
            self.t_start = self.rollout_s = self.t_rollout = 0.0
            self.steps0 = 0

        def _on_rollout_start(self) -> None:
            if self.rollouts == 1:  # warm-up done: start counting
                self.t_start = time.perf_counter()
                self.steps0 = self.num_timesteps
                wait.wait = 0.0
                TIMINGS.clear()
                venv.env_method("stdr_timings", reset=True)
            self.t_rollout = time.perf_counter()

        def _on_rollout_end(self) -> None:
            if self.rollouts >= 1:
                self.rollout_s += time.perf_counter() - self.t_rollout
            self.rollouts += 1

        def _on_step(self) -> bool:
            return True

    clock = Clock()
    total = args.n_envs * args.n_steps * (1 + args.iterations)
    try:
        model.learn(total_timesteps=total, callback=clock)
        elapsed = time.perf_counter() - clock.t_start
        steps = model.num_timesteps - clock.steps0
        workers = venv.env_method("stdr_timings")
    finally:
        venv.close()
    main = dict(TIMINGS)
    w = {k: sum(t.get(k, 0.0) for t in workers) for k in ("step", "render", "encode")}
    ms = 1000.0 / steps
    batches = steps / args.n_envs
    busy_mean_per_batch = w["step"] / args.n_envs / batches
    out = {
        "env_steps_per_s": steps / elapsed,
        "total": elapsed * ms,
        "venv wait": wait.wait * ms,
        "main encode": main.get("main_encode", 0.0) * ms,
        "heads": main.get("main_heads", 0.0) * ms,
        "update": (elapsed - clock.rollout_s) * ms,
        "physics": (w["step"] - w["render"] - w["encode"]) * ms,
        "render": w["render"] * ms,
        "encode": w["encode"] * ms,
        "sync": (wait.wait / batches - busy_mean_per_batch) * 1000.0 / args.n_envs,
    }
    out["policy+other"] = out["total"] - out["update"] - out["venv wait"] - out["main encode"] - out["heads"]
    if stdr is not None:
        cfg = stdr.config
        out["setting"] = (f"{getattr(cfg, 'render_profile', 'full')} {cfg.image_size}px {stdr.encoder_runtime} "
                          f"encode in {placement}")
    else:
        out["setting"] = "state only"
    return out


COLUMNS = ("total", "venv wait", "main encode", "heads", "policy+other", "update", "physics", "render", "encode",
           "sync")


def format_table(results: dict[str, dict], n_envs: int) -> str:
    dense = results["dense"]["total"]
    lines = [f"{'run':>44} {'steps/s':>8} {'x dense':>8} | " + " ".join(f"{c:>12}" for c in COLUMNS),
             f"{'':>44} {'':>8} {'':>8} | {'(ms per env step; physics/render/encode: worker core-ms)':>60}"]
    for name, r in results.items():
        lines.append(f"{name:>44} {r['env_steps_per_s']:8.1f} {r['total'] / dense:8.2f} | "
                     + " ".join(f"{r[c]:12.2f}" for c in COLUMNS))
    best = min((r for n, r in results.items() if n != "dense"), key=lambda r: r["total"], default=None)
    if best is not None:
        lines.append(f"best STDR: {best['setting']}: {best['total'] / dense:.2f}x the dense run's time per step "
                     f"(goal <= 4x), {best['env_steps_per_s']:.1f} env-steps/s (goal >= 150) with {n_envs} envs")
    return "\n".join(lines)


def combinations(args: Args) -> list[tuple[Path, str, str]]:
    """(checkpoint, runtime, placement) runs: `PATH` takes every --runtimes x --placements,
    `PATH:RUNTIME:PLACEMENT` (e.g. ckpt/bp-full:torch:workers) names one run."""
    from stdr_models.encoders import check_runtime

    out = []
    for entry in args.reward_checkpoints:
        parts = str(entry).rsplit(":", 2)
        if len(parts) == 3:
            path, runtimes, placements = Path(parts[0]), [parts[1]], [parts[2]]
        else:
            path, runtimes, placements = entry, args.runtimes, args.placements
        for r in runtimes:
            check_runtime(r)
        for p in placements:
            if p not in ("workers", "main"):
                raise SystemExit(f"placement must be workers or main, got {p!r} ({entry})")
        out += [(path, r, p) for r in runtimes for p in placements]
    return out


def main(argv=None) -> dict:
    import os

    from stdr_data.dataclass_cli import parse_dataclass

    args = parse_dataclass(Args, argv, __doc__)
    combinations(args)  # bad runtimes / placements fail before anything runs
    t0 = time.perf_counter()
    results = {"dense": run_one(args, "dense", None, "torch", "workers")}
    print(f"{'dense':>44}: {results['dense']['env_steps_per_s']:7.1f} env-steps/s", flush=True)
    for ckpt, runtime, placement in combinations(args):
        r = run_one(args, "stdr", ckpt, runtime, placement)
        name = f"{ckpt.name}: {r['setting']}"
        results[name] = r
        print(f"{name:>44}: {r['env_steps_per_s']:7.1f} env-steps/s", flush=True)
    table = format_table(results, args.n_envs)
    header = (f"# python -m recipes.bench_rl {' '.join(map(str, sys.argv[1:] if argv is None else argv))}".rstrip()
              + f"\n# {os.cpu_count()} CPUs, {args.n_envs} envs, {args.iterations} measured PPO iterations of "
              f"{args.n_envs * args.n_steps} steps per run; bench wall {time.perf_counter() - t0:.0f} s")
    print(header)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(header + "\n" + table + "\n")
    return results


if __name__ == "__main__":
    main()
