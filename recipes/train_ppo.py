"""PPO (Stable-Baselines3) on a MetaWorld, ManiSkill or Franka Kitchen task with the reward under study.

    python -m recipes.train_ppo --task drawer-open-v3 --reward dense --seed 0
    python -m recipes.train_ppo --task drawer-open-v3 --reward stdr --reward-checkpoint checkpoints/drawer-open
    python -m recipes.train_ppo --task button-press-v3 --reward sparse --config cpu-small --seed 1
    python -m recipes.train_ppo --run-dir runs/drawer-open-v3/stdr/seed0 --resume   # continue a run
    python -m recipes.train_ppo --run-dir runs/drawer-open-v3/stdr/seed0 --resume --total-steps 200000
    python -m recipes.train_ppo --env maniskill --task PushCube-v1 --reward dense --config cpu-small
    python -m recipes.train_ppo --task button-press-v3 --reward stdr --reward-checkpoint ckpt/bp --reward-form paper

Learned rewards (STDR, VIP, LIV) take a reward form (`--reward-form paper | capped | potential`,
stdr_models.reward_forms; the default is recorded in config.json) and STDR a stage hysteresis
(`--stage-hysteresis m`: a higher stage is paid after m consecutive predictions of it).

The policy observes the state vector; the reward model (STDR variants only) sees the rendered
camera it was trained on. Rewards share one scale, [0, 1] with 1.0 on success; episodes end at
success or the horizon, and success pays the absorbing-state return 1/(1-gamma) (see
stdr_models.wrappers.AbsorbingSuccess; `--success-reward once` pays a single 1.0 instead).

A run folder `<out>/<task>/<reward>/seed<seed>/` holds everything needed to reproduce or resume it:
config.json (every argument, resolved), eval.csv (one row per evaluation), tb/ (TensorBoard),
last.zip + last_vecnormalize.pkl (every evaluation), best.zip + best_vecnormalize.pkl.
Evaluation: every `--eval-every` env steps, `--eval-episodes` deterministic episodes on fixed
initial configurations (the same for every run), success measured by the env.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Budgets per configuration (values override the defaults below; flags given explicitly win).
# paper: the paper's budget (2M steps, 4 seeds, the env's 500-step episodes) for a many-core/GPU machine.
# cpu-small: what fits about an hour on 2 CPU cores for one task: stdr/sparse/dense x 2 seeds (STDR runs dominate).
CONFIGS: dict[str, dict] = {
    "paper": {"total_steps": 2_000_000, "n_envs": 8, "horizon": 500, "eval_every": 20_000, "eval_episodes": 50},
    "cpu-small": {"total_steps": 40_000, "n_envs": 4, "n_steps": 512, "horizon": 200, "eval_every": 4_000,
                  "eval_episodes": 10},
}
# Per-platform settings over the preset: ManiSkill's own PPO baseline (examples/baselines/ppo: gamma 0.8,
# GAE lambda 0.9, 8 update epochs, target KL 0.1) on its 50-step episodes.
PLATFORM_SETTINGS: dict[str, dict] = {
    "maniskill": {"horizon": 50, "gamma": 0.8, "gae_lambda": 0.9, "n_epochs": 8, "target_kl": 0.1},
}
EVAL_SEED = 10_000  # evaluation configurations: seeds EVAL_SEED + i, shared by every run
CSV_FIELDS = ("steps", "wall_time_s", "env_steps_per_s", "eval_success_rate", "eval_mean_length",
              "eval_truth_stage", "eval_grasp_rate",
              "train_success_rate", "train_mean_return", "stdr_mean_stage", "stdr_ood_rate")


@dataclass
class Args:
    env: str = "metaworld"  # platform: metaworld | maniskill | kitchen (task: sub-tasks joined by commas)
    task: str = "drawer-open-v3"
    reward: str = "stdr"  # stdr | stdr-stage-only | stdr-progress-only | stdr-no-grasp | sparse | dense | vip | liv
    reward_checkpoint: Path | None = None  # STDR (or VIP/LIV, recipes.train_goal_reward) checkpoint folder
    reward_form: str | None = None  # learned rewards: paper | capped | potential (None: the default, recorded)
    reward_cap: float | None = None  # capped form: the non-success reward's ceiling c < 1 (None: the default)
    stage_hysteresis: int = 1  # STDR: consecutive predictions before a higher stage is paid (1: none)
    config: str | None = None  # a budget preset: cpu-small | paper
    seed: int = 0
    total_steps: int = 100_000  # environment steps (over all envs)
    n_envs: int = 2
    horizon: int | None = None  # episode length limit (None: the env's, 500 for MetaWorld)
    device: str = "auto"  # the policy's and the reward model's device
    out: Path = Path("runs")
    run_dir: Path | None = None  # default: <out>/<task>/<reward>/seed<seed>
    resume: bool = False  # continue the run in run_dir from its last checkpoint
    overwrite: bool = False
    eval_every: int = 10_000
    eval_episodes: int = 10
    success_reward: str = "absorbing"  # absorbing: success pays 1/(1-gamma); once: a single 1.0
    render_size: int | None = None  # camera resolution for STDR (default: the model's input size)
    vec: str = "subproc"  # subproc | dummy
    encode_in_workers: bool = True  # STDR on CPU with subproc: each env worker encodes its own frames
    torch_threads: int = 1  # intra-op threads in the main process (the env workers use the other cores)
    # PPO: settings that learn MetaWorld stably with normalised observations and rewards
    learning_rate: float = 3e-4
    n_steps: int = 1024  # rollout length per env
    batch_size: int = 256
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    net_arch: list[int] = dataclasses.field(default_factory=lambda: [256, 256])
    log_std_init: float = -0.5
    progress: bool = True

    def __post_init__(self) -> None:
        from stdr_models.envs import check_reward

        check_reward(self.reward)
        if self.reward_form is not None or self.reward_cap is not None or self.stage_hysteresis != 1:
            from stdr_models.reward_forms import DEFAULT_REWARD_CAP, check_reward_form

            check_reward_form(self.reward_form or "paper", DEFAULT_REWARD_CAP if self.reward_cap is None
                              else self.reward_cap, self.stage_hysteresis)
        if self.config is not None and self.config not in CONFIGS:
            raise ValueError(f"unknown --config {self.config!r}; choose one of {', '.join(CONFIGS)}")
        if self.total_steps < 1 or self.n_envs < 1 or self.eval_every < 1 or self.eval_episodes < 0:
            raise ValueError("total_steps, n_envs and eval_every must be >= 1, eval_episodes >= 0")


def resolve_args(args: Args) -> Args:
    """Apply the --config preset, then the platform's settings, to the fields left at their defaults;
    fill in the reward form (learned rewards) and the run folder."""
    from stdr_models.envs import needs_images

    defaults = Args(reward=args.reward)
    preset = (CONFIGS[args.config] if args.config is not None else {}) | PLATFORM_SETTINGS.get(args.env, {})
    for key, value in preset.items():
        if getattr(args, key) == getattr(defaults, key):
            setattr(args, key, value)
    if needs_images(args.reward):  # record the form actually used
        from stdr_models.reward_forms import DEFAULT_REWARD_CAP, DEFAULT_REWARD_FORM

        args.reward_form = args.reward_form or DEFAULT_REWARD_FORM
        args.reward_cap = DEFAULT_REWARD_CAP if args.reward_cap is None else args.reward_cap
    if args.run_dir is None:
        args.run_dir = args.out / args.task / args.reward / f"seed{args.seed}"
    return args


def save_config(args: Args, path: Path) -> None:
    d = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(args).items()}
    path.write_text(json.dumps(d, indent=2) + "\n")


def load_args(run_dir: Path) -> Args:
    """The arguments a run was started with (what --resume continues)."""
    path = run_dir / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.json, so no run to resume there")
    d = json.loads(path.read_text())
    hints = {f.name: f for f in dataclasses.fields(Args)}
    unknown = set(d) - set(hints)
    if unknown:
        raise ValueError(f"{path}: unknown fields {sorted(unknown)}")
    for key in ("reward_checkpoint", "out", "run_dir"):
        if d.get(key) is not None:
            d[key] = Path(d[key])
    if "reward_form" not in d and d.get("reward") not in ("sparse", "dense"):
        d["reward_form"] = "paper"  # runs from before the reward forms were trained on the paper's form
    return Args(**d)


def evaluate(model, norm, spec, episodes: int, seed: int = EVAL_SEED) -> dict[str, float]:
    """Deterministic episodes on fixed initial configurations (seeds seed + i).

    Returns success_rate, mean_length and, from the env's privileged ground truth (never seen by the
    policy or the reward), truth_stage: the mean of the highest truth stage each episode reached (0 ..
    K-1; it tells ablations apart long before any of them succeeds), and grasp_rate: the fraction of
    episodes in which the object was grasped at some point.
    """
    nan = float("nan")
    if episodes == 0:
        return {"success_rate": nan, "mean_length": nan, "truth_stage": nan, "grasp_rate": nan}
    env = spec.make(truth=True)
    successes, lengths, stages, grasps = [], [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        done, t, success = False, 0, False
        stage, grasp = info.get("truth_stage", nan), bool(info.get("truth_grasp", False))
        while not done:
            action, _ = model.predict(norm.normalize_obs(obs).astype(np.float32), deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            success = success or bool(info["is_success"])
            stage = max(stage, info.get("truth_stage", nan))
            grasp = grasp or bool(info.get("truth_grasp", False))
            done, t = terminated or truncated, t + 1
        successes.append(success)
        lengths.append(t)
        stages.append(stage)
        grasps.append(grasp)
    env.close()
    return {"success_rate": float(np.mean(successes)), "mean_length": float(np.mean(lengths)),
            "truth_stage": float(np.mean(stages)), "grasp_rate": float(np.mean(grasps))}


def make_callback(args: Args, spec, venv, stdr, run_dir: Path, start_steps: int, best: float):
    from stable_baselines3.common.callbacks import BaseCallback

    class EvalCSV(BaseCallback):
        """Evaluates every eval_every steps; writes eval.csv, TensorBoard scalars and checkpoints."""

        def __init__(self) -> None:
            super().__init__()
            self.best = best
            self.next_eval = (start_steps // args.eval_every + 1) * args.eval_every
            self.t0, self.s0 = time.time(), start_steps
            self.stages: list[float] = []
            self.ood: list[float] = []

        def _on_step(self) -> bool:
            last = getattr(stdr, "last", None)  # STDR's last output (the VIP/LIV baselines have none)
            if last is not None:
                self.stages.append(float(last.stage.float().mean()))
                self.ood.append(float((last.vae_error > stdr.config.delta).float().mean()))
            if self.num_timesteps >= self.next_eval:
                self.next_eval += args.eval_every
                self.write_row()
            return True

        def write_row(self) -> None:
            m = self.model
            vn = m.get_env()
            result = evaluate(m, vn, spec, args.eval_episodes)
            success = result["success_rate"]
            elapsed = time.time() - self.t0
            prior = read_eval_csv(run_dir / "eval.csv")
            wall = (prior[-1]["wall_time_s"] if prior else 0.0) + elapsed
            row = {
                "steps": self.num_timesteps, "wall_time_s": round(wall, 1),
                "env_steps_per_s": round((self.num_timesteps - self.s0) / max(elapsed, 1e-9), 1),
                "eval_success_rate": success, "eval_mean_length": result["mean_length"],
                "eval_truth_stage": result["truth_stage"], "eval_grasp_rate": result["grasp_rate"],
                "train_success_rate": float(np.mean(m.ep_success_buffer)) if m.ep_success_buffer else float("nan"),
                "train_mean_return": (float(np.mean([e["r"] for e in m.ep_info_buffer]))
                                      if m.ep_info_buffer else float("nan")),
                "stdr_mean_stage": float(np.mean(self.stages)) if self.stages else float("nan"),
                "stdr_ood_rate": float(np.mean(self.ood)) if self.ood else float("nan"),
            }
            self.t0, self.s0, self.stages, self.ood = time.time(), self.num_timesteps, [], []
            append_eval_csv(run_dir / "eval.csv", row)
            for key in ("eval_success_rate", "eval_mean_length", "eval_truth_stage", "eval_grasp_rate",
                        "stdr_mean_stage", "stdr_ood_rate"):
                self.logger.record(f"eval/{key}", row[key])
            save_checkpoint(m, vn, run_dir, "last")
            if success > self.best or not (run_dir / "best.zip").exists():
                self.best = max(success, self.best) if success == success else self.best
                save_checkpoint(m, vn, run_dir, "best")
            if args.progress:
                print(f"[{args.task} {args.reward} seed {args.seed}] {self.num_timesteps} steps: "
                      f"eval success {success:.2f}, {row['env_steps_per_s']:.0f} env-steps/s", flush=True)

    return EvalCSV()


def save_checkpoint(model, venv, run_dir: Path, name: str) -> None:
    """Policy + normalisation statistics, each written atomically (tmp file, then rename)."""
    for suffix, save in ((".zip", model.save), ("_vecnormalize.pkl", venv.save)):
        final = run_dir / f"{name}{suffix}"
        tmp = run_dir / f".{name}{suffix}.tmp{suffix[-4:]}"
        save(str(tmp))
        tmp.replace(final)


def read_eval_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def append_eval_csv(path: Path, row: dict) -> None:
    """Append a row; a run resumed from an older version keeps its file's columns."""
    fields = CSV_FIELDS
    if path.exists():
        with path.open() as f:
            fields = tuple(next(csv.reader(f), CSV_FIELDS))
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, float("nan")) for k in fields})
        f.flush()


def task_fit_warning(env: str, task: str, config) -> str | None:
    """Why a reward checkpoint may belong to another task: another K than the task's stages, or
    other stage names where it was trained on simulator truth (a VLM annotation may choose its own)."""
    try:
        if env == "metaworld":
            from stdr_data.stages.metaworld import stage_spec
        elif env == "maniskill":
            from stdr_data.stages.maniskill import stage_spec
        else:
            return None
        names = list(stage_spec(task).names)
    except (ImportError, ValueError):
        return None
    trained = list(config.stage_names)
    if len(trained) != len(names) or (config.label_source == "truth" and trained != names):
        return (f"the reward checkpoint has stages {trained} ({config.label_source} labels), {task} has {names}: "
                "is it a checkpoint for another task?")
    return None


def main(argv=None) -> Path:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from stdr_data.dataclass_cli import parse_dataclass
    from stdr_data.writer import OutputLock
    from stdr_models.envs import EnvSpec, make_vec_env
    from stdr_models.online import resolve_device

    args = parse_dataclass(Args, argv, __doc__)
    extend = None
    if args.resume:
        if args.run_dir is None:
            raise SystemExit("--resume needs --run-dir (the folder of the run to continue)")
        if not (args.run_dir / "config.json").is_file():
            raise SystemExit(f"--resume: {args.run_dir} holds no run (no config.json)")
        extend = args.total_steps if args.total_steps != Args.total_steps else None
        args = dataclasses.replace(load_args(args.run_dir), resume=True, run_dir=args.run_dir)
        if extend is not None:  # `--resume --total-steps N` continues a run to a larger budget
            args.total_steps = extend
    args = resolve_args(args)
    run_dir: Path = args.run_dir
    # Everything is checked before anything is written: a failed command leaves no run folder behind.
    if not args.resume:
        if run_dir.exists() and any(run_dir.iterdir()):
            if not args.overwrite:
                raise SystemExit(f"{run_dir} holds a run already: --resume continues it, --overwrite replaces it")
            if not (run_dir / "config.json").is_file():
                raise SystemExit(f"{run_dir} is not a run folder made by train_ppo (no config.json): refusing to "
                                 "replace it; choose another --run-dir/--out")
    elif not (run_dir / "last.zip").exists():
        raise SystemExit(f"{run_dir}: no last.zip to resume from (the run stopped before its first evaluation); "
                         "start it again with --overwrite")

    torch.set_num_threads(args.torch_threads)
    device = resolve_device(args.device)
    spec = EnvSpec(args.env, args.task, args.horizon)
    venv, stdr = make_vec_env(spec, args.reward, n_envs=args.n_envs, seed=args.seed, checkpoint=args.reward_checkpoint,
                              device=device, gamma=args.gamma, success_reward=args.success_reward,
                              render_size=args.render_size, vec=args.vec, encode_in_workers=args.encode_in_workers,
                              reward_form=args.reward_form, reward_cap=args.reward_cap,
                              stage_hysteresis=args.stage_hysteresis)
    stage_names = getattr(getattr(stdr, "config", None), "stage_names", None)  # STDR, not VIP/LIV
    if stage_names is not None and (warning := task_fit_warning(args.env, args.task, stdr.config)):
        print(f"WARNING: {warning}", file=sys.stderr, flush=True)
    try:
        lock = OutputLock(run_dir, what="train_ppo run")  # one run per folder, held until this one ends
    except BaseException:
        venv.close()
        raise
    if not args.resume:
        if run_dir.exists() and any(run_dir.iterdir()):
            import shutil

            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(args, run_dir / "config.json")
    elif extend is not None:
        save_config(args, run_dir / "config.json")
    start_steps, best = 0, -1.0
    if args.resume:
        venv = VecNormalize.load(str(run_dir / "last_vecnormalize.pkl"), venv)
        model = PPO.load(run_dir / "last.zip", env=venv, device=device)
        start_steps = model.num_timesteps
        rows = read_eval_csv(run_dir / "eval.csv")
        best = max((r["eval_success_rate"] for r in rows), default=-1.0)
        rows = [r for r in rows if r["steps"] <= start_steps]  # evaluations after the checkpoint are redone
        (run_dir / "eval.csv").unlink(missing_ok=True)
        for r in rows:
            append_eval_csv(run_dir / "eval.csv", r)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=args.gamma)
        policy_kwargs = {"net_arch": {"pi": args.net_arch, "vf": args.net_arch}, "activation_fn": torch.nn.Tanh,
                         "log_std_init": args.log_std_init}
        model = PPO("MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
                    batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma, gae_lambda=args.gae_lambda,
                    clip_range=args.clip_range, ent_coef=args.ent_coef, vf_coef=args.vf_coef,
                    max_grad_norm=args.max_grad_norm, target_kl=args.target_kl, policy_kwargs=policy_kwargs,
                    tensorboard_log=str(run_dir / "tb"), seed=args.seed, device=device, verbose=0)
    callback = make_callback(args, spec, venv, stdr, run_dir, start_steps, best)
    try:
        model.learn(total_timesteps=max(args.total_steps - start_steps, 0), callback=callback,
                    reset_num_timesteps=not args.resume, tb_log_name="ppo", progress_bar=args.progress)
        if model.num_timesteps % args.eval_every:  # the final evaluation
            callback.write_row()
    finally:
        venv.close()
        lock.release()
    return run_dir


if __name__ == "__main__":
    from stdr_data.dataclass_cli import run_main

    raise SystemExit(run_main(main))
