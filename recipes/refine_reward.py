"""Adversarial refinement of an STDR reward model against the policy it trains (issue 14, point 3).

    python -m recipes.refine_reward --task button-press-v3 --dataset data/metaworld/button-press-v3 \\
        --reward-checkpoint ckpt/button-press-v3 --out runs/refine/button-press-v3 --rounds 3 --chunk-steps 8192 \\
        --config cpu-small
    python -m recipes.refine_reward --out runs/refine/button-press-v3 --resume          # after an interruption
    python -m recipes.refine_reward --out runs/refine/button-press-v3 --resume --rounds 5   # more rounds

Each round r: (1) a PPO chunk: the agent (one recipes.train_ppo run, `<out>/ppo`, resumed from round to
round) trains `--chunk-steps` more env steps on reward model r (PPO stops at whole rollouts: make it a
multiple of n_envs x n_steps); (2) its rollouts are recorded
(recipes.record_policy, initial configurations seed 30000 + 1000 r, disjoint from the evaluation's);
(3) the failed rollouts that model r scores high, i.e. whose `--quantile` quantile of the per-frame
reward (no success override) reaches `--score-threshold`, are kept as negatives: a failure that only
made partial progress is left out, so partial progress stays rewarded; (4) reward model r + 1 is
trained (recipes.train_reward's code path) on the dataset plus every negative kept so far.
This automates what was done once by hand with record_policy + train_reward --negatives.

The folder keeps everything: refine.json (the arguments and which steps of which round are done,
written atomically after each step: `--resume` continues from there), round<r>/reward (model r + 1),
round<r>/rollouts (LeRobot dataset), round<r>/selected.json (per rollout: success, score, kept),
round<r>/eval.csv and round<r>/last.zip (the agent's curve and policy after round r's chunk).
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STEPS = ("ppo", "record", "select", "retrain")


@dataclass
class Args:
    out: Path = Path("runs/refine")
    resume: bool = False  # continue the refinement in --out (its refine.json); --rounds may grow
    env: str = "metaworld"
    task: str = "button-press-v3"
    dataset: Path | None = None  # the reward model's training dataset (expert demos + random rollouts)
    labels: str = "truth"  # the stage labels of --dataset: truth | active (train_reward --labels)
    reward_checkpoint: Path | None = None  # round 0's reward model (trained on --dataset)
    reward: str = "stdr"
    reward_form: str | None = None  # the PPO runs' reward form (None: train_ppo's default)
    rounds: int = 3
    chunk_steps: int = 8192  # PPO env steps per round
    config: str | None = None  # train_ppo budget preset, e.g. cpu-small (n_envs, horizon, n_steps, eval_episodes)
    ppo_flags: str = ""  # more train_ppo flags for the agent's run, one string: "--n-envs 2 --horizon 100"
    eval_every: int = 2048
    seed: int = 0
    rollouts: int = 10  # policy episodes recorded per round
    quantile: float = 0.9  # of a failed rollout's per-frame reward ...
    score_threshold: float = 0.9  # ... at or above which it is kept as a negative
    reward_epochs: int = 30  # train_reward --epochs for each retraining
    reward_steps: int | None = None  # train_reward --steps (overrides epochs)
    window: int | None = None  # train_reward --window (default: round 0's model's)
    consistency: bool = True  # train_reward --consistency
    device: str = "auto"
    cache_dir: Path | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.chunk_steps < 1 or self.rollouts < 1:
            raise ValueError("--rounds, --chunk-steps and --rollouts must be >= 1")
        if not 0.0 <= self.quantile <= 1.0:
            raise ValueError(f"--quantile must be in [0, 1], got {self.quantile}")


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)


def _args_dict(args: Args) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(args).items()}


def load_state(out: Path) -> tuple[Args, dict]:
    path = out / "refine.json"
    if not path.exists():
        raise SystemExit(f"{out}: no refine.json, so no refinement to resume there")
    state = json.loads(path.read_text())
    d = state["args"]
    for key in ("out", "dataset", "reward_checkpoint", "cache_dir"):
        if d.get(key) is not None:
            d[key] = Path(d[key])
    return Args(**d), state


def reward_model_of_round(out: Path, args: Args, r: int) -> Path:
    """The reward model the agent trains on in round r (round 0: the given one)."""
    return args.reward_checkpoint if r == 0 else out / f"round{r - 1}" / "reward"


def ppo_chunk(args: Args, out: Path, r: int) -> Path:
    """Round r's PPO chunk: the agent's run continued to (r + 1) * chunk_steps on reward model r."""
    from recipes import train_ppo

    run = out / "ppo"
    ckpt = reward_model_of_round(out, args, r)
    total = (r + 1) * args.chunk_steps
    if not (run / "last.zip").exists():
        argv = ["--env", args.env, "--task", args.task, "--reward", args.reward, "--reward-checkpoint", str(ckpt),
                "--total-steps", str(total), "--eval-every", str(args.eval_every), "--seed", str(args.seed),
                "--run-dir", str(run), "--device", args.device, "--overwrite"]
        argv += ["--config", args.config] if args.config else []
        argv += ["--reward-form", args.reward_form] if args.reward_form else []
        argv += shlex.split(args.ppo_flags)
        argv += [] if args.progress else ["--no-progress"]
        train_ppo.main(argv)
    else:  # the same run, now scored by reward model r
        run_args = dataclasses.replace(train_ppo.load_args(run), reward_checkpoint=ckpt)
        train_ppo.save_config(run_args, run / "config.json")
        train_ppo.main(["--run-dir", str(run), "--resume", "--total-steps", str(total)])
    rd = out / f"round{r}"
    rd.mkdir(parents=True, exist_ok=True)
    for name in ("eval.csv", "last.zip", "last_vecnormalize.pkl"):
        shutil.copy2(run / name, rd / name)
    return run


def record(args: Args, out: Path, r: int) -> Path:
    from recipes import record_policy

    dst = out / f"round{r}" / "rollouts"
    argv = [str(out / "ppo"), "--episodes", str(args.rollouts), "--out", str(dst), "--seed",
            str(30_000 + 1000 * r), "--overwrite"]
    return record_policy.main(argv + ([] if args.progress else ["--no-progress"]))


def select(args: Args, out: Path, r: int) -> dict:
    """Round r's failed rollouts that reward model r scores high (the episodes kept as negatives)."""
    from recipes.eval_reward import score_episodes
    from recipes.train_reward import load_negatives
    from stdr_models.online import STDRReward, resolve_device

    device = resolve_device(args.device)
    model = STDRReward.from_pretrained(reward_model_of_round(out, args, r), device=device).model
    cfg = model.config
    rollouts = out / f"round{r}" / "rollouts"
    try:
        failed = load_negatives(rollouts, cfg.camera, cfg.image_size, cfg.encoder, cfg.encoder_pretrained, device,
                                args.cache_dir, getattr(cfg, "render_profile", "full"))
    except SystemExit:  # every rollout succeeded: nothing to add
        failed = []
    scores = score_episodes(model, failed, device) if failed else {}
    rows = [{"episode": e.episode, "success": False, "length": len(e),
             "score": float(np.quantile(scores[e.episode]["reward"], args.quantile)),
             "reward_mean": float(scores[e.episode]["reward"].mean())} for e in failed]
    for row in rows:
        row["kept"] = row["score"] >= args.score_threshold
    result = {"round": r, "rollouts": args.rollouts, "failed": len(rows), "kept": sum(r["kept"] for r in rows),
              "quantile": args.quantile, "score_threshold": args.score_threshold, "episodes": rows}
    _write_json(out / f"round{r}" / "selected.json", result)
    return result


def retrain(args: Args, out: Path, r: int) -> Path:
    """Reward model r + 1: the dataset plus the negatives kept in rounds 0..r."""
    from recipes import train_reward
    from recipes.train_reward import load_negatives
    from stdr_models.features import dataset_fingerprint
    from stdr_models.modeling_stdr import load_config
    from stdr_models.online import resolve_device

    device = resolve_device(args.device)
    base = load_config(args.reward_checkpoint)
    extra, sources = [], {}
    for k in range(r + 1):
        kept = {e["episode"] for e in json.loads((out / f"round{k}" / "selected.json").read_text())["episodes"]
                if e["kept"]}
        if not kept:
            continue
        path = out / f"round{k}" / "rollouts"
        eps = load_negatives(path, base.camera, base.image_size, base.encoder, base.encoder_pretrained, device,
                             args.cache_dir, getattr(base, "render_profile", "full"))
        extra += [e for e in eps if e.episode in kept]
        sources[f"{path} (episodes {sorted(kept)})"] = dataset_fingerprint(path)
    dst = out / f"round{r}" / "reward"
    targs = train_reward.Args(dataset=args.dataset, out=dst, labels=args.labels, camera=base.camera,
                              encoder=base.encoder, random_encoder=not base.encoder_pretrained,
                              image_size=base.image_size, window=args.window or base.window, epochs=args.reward_epochs,
                              steps=args.reward_steps, consistency=args.consistency, use_stage=base.use_stage,
                              use_progress=base.use_progress, use_grasp_gate=base.use_grasp_gate,
                              use_ood_gates=base.use_ood_gates, seed=args.seed + r + 1, device=args.device,
                              overwrite=True, cache_dir=args.cache_dir)
    if not extra:  # nothing new to learn from: round r + 1 keeps model r
        prev = reward_model_of_round(out, args, r)
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(prev, dst)
        return dst
    return train_reward.train(targs, extra_negatives=extra, extra_sources=sources)


def main(argv=None) -> Path:
    from stdr_data.dataclass_cli import parse_dataclass

    args = parse_dataclass(Args, argv, __doc__)
    out = args.out
    if args.resume:
        rounds = args.rounds if args.rounds != Args.rounds else None
        args, state = load_state(out)
        if rounds is not None:
            args.rounds = rounds
        state["args"] = _args_dict(args)
    else:
        if args.dataset is None or args.reward_checkpoint is None:
            raise SystemExit("--dataset (the reward model's training data) and --reward-checkpoint (round 0's "
                             "model) are needed to start a refinement")
        if not (args.reward_checkpoint / "config.json").exists():
            raise SystemExit(f"--reward-checkpoint {args.reward_checkpoint}: no STDR checkpoint (config.json) there")
        if (out / "refine.json").exists():
            raise SystemExit(f"{out} holds a refinement already: --resume continues it")
        out.mkdir(parents=True, exist_ok=True)
        state = {"args": _args_dict(args), "done": []}
        _write_json(out / "refine.json", state)
    steps = {"ppo": ppo_chunk, "record": record, "select": select, "retrain": retrain}
    for r in range(args.rounds):
        for step in STEPS:
            if f"{r}:{step}" in state["done"]:
                continue
            if args.progress:
                print(f"[refine round {r}] {step}", flush=True)
            result = steps[step](args, out, r)
            if step == "select" and args.progress:
                print(f"[refine round {r}] {result['kept']} of {result['failed']} failed rollouts kept as negatives",
                      flush=True)
            state["done"].append(f"{r}:{step}")
            _write_json(out / "refine.json", state)
    return out


if __name__ == "__main__":
    main()
