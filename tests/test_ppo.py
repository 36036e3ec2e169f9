"""PPO with each reward type end to end (real MetaWorld, a tiny STDR checkpoint trained in the test
session), success and auto-reset under SubprocVecEnv, resume, and plot_curves on the recipe's CSVs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recipes import plot_curves, train_ppo
from stdr_models.reward_forms import DEFAULT_REWARD_FORM

TINY = ["--task", "pick-place-v3", "--total-steps", "256", "--n-envs", "2", "--n-steps", "64", "--batch-size", "64",
        "--n-epochs", "1", "--eval-every", "128", "--eval-episodes", "1", "--horizon", "20", "--device", "cpu",
        "--no-progress"]


@pytest.fixture(scope="module")
def progress_only_model(tiny_model, tmp_path_factory):
    """A tiny checkpoint trained without the stage discriminator (for --reward stdr-progress-only)."""
    import dataclasses

    from stdr_models.modeling_stdr import load_config
    from stdr_models.training import train_stdr

    path, eps, _, _ = tiny_model
    cfg = dataclasses.replace(load_config(path), use_stage=False, grasp_stage=None)
    model, _ = train_stdr(cfg, eps, steps=20, progress=False)
    out = tmp_path_factory.mktemp("ckpt") / "progress-only"
    model.save_pretrained(out)
    return out


@pytest.mark.parametrize("reward,vec", [("stdr", "subproc"), ("stdr-stage-only", "dummy"),
                                        ("stdr-no-grasp", "dummy"), ("stdr-progress-only", "dummy"),
                                        ("sparse", "dummy"), ("dense", "subproc")])
def test_ppo_runs_with_each_reward(reward, vec, tiny_model, progress_only_model, tmp_path):
    ckpt = progress_only_model if reward == "stdr-progress-only" else tiny_model[0]
    flags = [*TINY, "--reward", reward, "--vec", vec, "--out", str(tmp_path)]
    if reward.startswith("stdr"):
        flags += ["--reward-checkpoint", str(ckpt)]
    run = train_ppo.main(flags)
    assert run == tmp_path / "pick-place-v3" / reward / "seed0"
    rows = train_ppo.read_eval_csv(run / "eval.csv")
    assert [r["steps"] for r in rows] == [128, 256]
    assert all(0.0 <= r["eval_success_rate"] <= 1.0 and r["env_steps_per_s"] > 0 for r in rows)
    assert all(0.0 <= r["eval_truth_stage"] <= 3.0 and 0.0 <= r["eval_grasp_rate"] <= 1.0 for r in rows)
    assert np.isfinite(rows[-1]["train_mean_return"])
    stage = rows[-1]["stdr_mean_stage"]
    if reward.startswith("stdr"):
        assert 0.0 <= stage <= 3.0
    else:
        assert np.isnan(stage), "env rewards render nothing and score nothing"
    for name in ("config.json", "last.zip", "last_vecnormalize.pkl", "best.zip", "best_vecnormalize.pkl"):
        assert (run / name).exists(), name
    assert list((run / "tb").rglob("events.out.tfevents.*")), "TensorBoard logs"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["reward"] == reward and cfg["total_steps"] == 256 and cfg["horizon"] == 20


def test_resume_continues_the_run(tmp_path):
    run = train_ppo.main([*TINY, "--reward", "dense", "--vec", "dummy", "--out", str(tmp_path)])
    # an evaluation written after the last checkpoint (the run died in between) is redone on resume
    train_ppo.append_eval_csv(run / "eval.csv", {k: 999 for k in train_ppo.CSV_FIELDS})
    with pytest.raises(SystemExit, match="--resume"):
        train_ppo.main([*TINY, "--reward", "dense", "--out", str(tmp_path)])
    train_ppo.main(["--run-dir", str(run), "--resume", "--total-steps", "512"])
    rows = train_ppo.read_eval_csv(run / "eval.csv")
    assert [r["steps"] for r in rows] == [128, 256, 384, 512]
    walls = [r["wall_time_s"] for r in rows]
    assert walls == sorted(walls), "wall time accumulates across the resume"
    from stable_baselines3 import PPO

    assert PPO.load(run / "last.zip").num_timesteps == 512
    assert json.loads((run / "config.json").read_text())["total_steps"] == 512


def test_bad_reward_arguments(tiny_model, tmp_path):
    with pytest.raises(ValueError, match="unknown reward"):
        train_ppo.main([*TINY, "--reward", "shaped", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="--reward-checkpoint"):
        train_ppo.main([*TINY, "--reward", "stdr", "--out", str(tmp_path / "a")])
    with pytest.raises(ValueError, match="--no-use-stage"):
        train_ppo.main([*TINY, "--reward", "stdr-progress-only", "--reward-checkpoint", str(tiny_model[0]),
                        "--out", str(tmp_path / "b")])
    with pytest.raises(ValueError, match="is not an STDR checkpoint: no config.json"):
        train_ppo.main([*TINY, "--reward", "stdr", "--reward-checkpoint", str(tmp_path), "--out", str(tmp_path / "c")])
    assert not (tmp_path / "c").exists(), "nothing is written before the input is valid"


def test_evaluation_reports_truth_stage_and_grasp():
    """evaluate() on the scripted pick-place expert reaches the last truth stage with a grasp; a policy
    that never moves stays in stage 0 without one (the ablation metrics before anything succeeds)."""
    from metaworld.policies import ENV_POLICY_MAP

    from stdr_models.envs import EnvSpec

    class Identity:
        def normalize_obs(self, obs):
            return obs

    class Scripted:
        def __init__(self, act):
            self.act = act

        def predict(self, obs, deterministic=True):
            return self.act(obs), None

    spec = EnvSpec("metaworld", "pick-place-v3", 150)
    expert = ENV_POLICY_MAP["pick-place-v3"]()
    good = train_ppo.evaluate(Scripted(lambda o: np.clip(expert.get_action(o), -1, 1)), Identity(), spec, 2)
    assert good["success_rate"] == 1.0 and good["truth_stage"] == 3.0 and good["grasp_rate"] == 1.0
    idle = train_ppo.evaluate(Scripted(lambda o: np.zeros(4, np.float32)), Identity(), spec, 1)
    assert idle == {"success_rate": 0.0, "mean_length": 150.0, "truth_stage": 0.0, "grasp_rate": 0.0}


def _expert_vec_env(reward: str, success_reward: str, horizon: int):
    from stdr_models.envs import EnvSpec, make_vec_env

    spec = EnvSpec("metaworld", "button-press-v3", horizon)
    return make_vec_env(spec, reward, n_envs=2, seed=3, gamma=0.9, success_reward=success_reward, vec="subproc")[0]


@pytest.mark.parametrize("success_reward", ["absorbing", "once"])
def test_success_ends_the_episode_under_subproc(success_reward):
    """The scripted expert succeeds: that step is terminal (not truncated), pays 1/(1-gamma) (or 1.0),
    and the env auto-resets to a new initial configuration."""
    from metaworld.policies import ENV_POLICY_MAP

    expert = ENV_POLICY_MAP["button-press-v3"]()
    venv = _expert_vec_env("sparse", success_reward, horizon=200)
    obs = venv.reset()
    finished = []
    for _ in range(200):
        obs, rewards, dones, infos = venv.step(np.stack([np.clip(expert.get_action(o), -1, 1) for o in obs]))
        for i in np.flatnonzero(dones):
            assert infos[i]["is_success"] and not infos[i]["TimeLimit.truncated"]
            assert rewards[i] == pytest.approx(10.0 if success_reward == "absorbing" else 1.0)
            assert "terminal_observation" in infos[i] and "episode" in infos[i]
            assert not np.allclose(obs[i], infos[i]["terminal_observation"]), "auto-reset to a new episode"
            finished.append(i)
        assert all(r == 0.0 for j, r in enumerate(rewards) if not dones[j])
        if len(set(finished)) == 2:
            break
    venv.close()
    assert set(finished) == {0, 1}


def test_horizon_truncates_without_the_success_payment():
    venv = _expert_vec_env("dense", "absorbing", horizon=5)
    venv.reset()
    for _ in range(5):
        _, rewards, dones, infos = venv.step(np.zeros((2, 4), np.float32))
        assert ((rewards >= 0) & (rewards <= 1)).all()
    assert dones.all() and all(i["TimeLimit.truncated"] and not i["is_success"] for i in infos)
    assert all(0 <= i["env_reward"] <= 10 for i in infos)
    venv.close()


def test_plot_curves_on_recipe_csvs(tmp_path):
    """Runs written with the recipe's own writers: the table's figures follow from the rows."""
    values = {("button-press-v3", "stdr"): [[0.0, 0.5, 1.0], [0.0, 1.0, 0.5]],
              ("button-press-v3", "sparse"): [[0.0, 0.0, 0.0], [0.0, 0.0, 0.2]],
              ("drawer-open-v3", "dense"): [[0.1, 0.4, 0.9], [0.3, 0.6, 0.7]]}
    for (task, reward), seeds in values.items():
        for seed, ys in enumerate(seeds):
            args = train_ppo.resolve_args(train_ppo.Args(task=task, reward=reward, seed=seed, out=tmp_path))
            args.run_dir.mkdir(parents=True)
            train_ppo.save_config(args, args.run_dir / "config.json")
            for k, y in enumerate(ys):
                row = {f: 0.0 for f in train_ppo.CSV_FIELDS} | {"steps": 1000 * (k + 1), "eval_success_rate": y}
                train_ppo.append_eval_csv(args.run_dir / "eval.csv", row)
    rows = plot_curves.main([str(tmp_path), "--out", str(tmp_path / "report")])
    by = {(r["task"], r["reward"]): r for r in rows}
    stdr = f"stdr:{DEFAULT_REWARD_FORM}"  # learned rewards are told apart by their reward form
    assert by[("button-press-v3", stdr)]["final_mean"] == pytest.approx(0.75)
    assert by[("button-press-v3", stdr)]["best_mean"] == pytest.approx(1.0)
    assert by[("button-press-v3", "sparse")]["best_std"] == pytest.approx(0.1)
    assert by[("drawer-open-v3", "dense")]["final_mean"] == pytest.approx(0.8)
    assert [r["reward"] for r in rows[:2]] == [stdr, "sparse"], "STDR first within a task"
    assert f"| button-press-v3 | STDR ({DEFAULT_REWARD_FORM}) | 2 |" in (tmp_path / "report" / "summary.md").read_text()
    png = tmp_path / "report" / "curves.png"
    assert png.stat().st_size > 10_000
    md = (tmp_path / "report" / "summary.md").read_text()
    assert "| drawer-open-v3 | Human-Dense | 2 | 3000 | 0.80 ± 0.10 | 0.80 ± 0.10 |" in md
    with pytest.raises(SystemExit, match="no run folders"):
        plot_curves.main([str(tmp_path / "empty")])


def test_eval_policy_and_table(tmp_path):
    from recipes import eval_policy, table

    for seed in (0, 1):
        train_ppo.main([*TINY, "--reward", "dense", "--vec", "dummy", "--seed", str(seed), "--out", str(tmp_path)])
    result = eval_policy.main([str(tmp_path / "pick-place-v3" / "dense" / "seed0"), "--episodes", "2"])
    assert result["episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0 and result["steps"] in (128, 256)
    assert (tmp_path / "pick-place-v3" / "dense" / "seed0" / "policy_eval_best.json").exists()
    rows = table.main([str(tmp_path), "--evaluate", "--episodes", "2", "--out", str(tmp_path / "t1")])
    assert [(r["method"], r["task"], r["seeds"]) for r in rows] == [("dense", "pick-place-v3", 2)]
    md = (tmp_path / "t1.md").read_text()
    assert "| Human-Dense |" in md and "(n=2)" in md
    with pytest.raises(SystemExit, match="no policy_eval_last.json"):
        table.main([str(tmp_path), "--checkpoint", "last"])


def test_diagnose_reward_on_the_policys_rollouts(tiny_model, tmp_path):
    from recipes import diagnose_reward

    run = train_ppo.main([*TINY, "--reward", "stdr", "--reward-checkpoint", str(tiny_model[0]), "--vec", "dummy",
                          "--out", str(tmp_path)])
    rows = diagnose_reward.main([str(run), "--episodes", "1"])
    r = rows[0]
    assert r["length"] == 20 and 0.0 <= r["reset_by_vae"] <= r["past_stage0"] <= 1.0
    assert 0.0 <= r["stdr_mean"] <= r["stdr_max"] <= 1.0 and 0.0 <= r["shaped_max"] <= 1.0
    assert (run / "diagnose_last.json").exists() and 0.0 <= r["ahead_of_truth"] <= 1.0
    hack = json.loads((run / "hacking_last.json").read_text())
    assert hack["reward_form"] == DEFAULT_REWARD_FORM and len(hack["per_episode"]) == 1
    ep = hack["per_episode"][0]
    failed = max(ep["return"], 0.0) if not ep["success"] else 0.0
    assert hack["return_without_success"] == pytest.approx(failed)
    assert hack["hacking_share"] == pytest.approx(failed / hack["return_total"] if hack["return_total"] > 0 else 0.0)
    dense = train_ppo.main([*TINY, "--reward", "dense", "--vec", "dummy", "--out", str(tmp_path)])
    rows = diagnose_reward.main([str(dense), "--episodes", "2"])  # any run: the hacking share only
    assert len(rows) == 1 and rows[0]["reward"] == "dense" and rows[0]["reward_form"] is None
    assert 0.0 <= rows[0]["hacking_share"] <= 1.0 and len(rows[0]["per_episode"]) == 2
    with pytest.raises(SystemExit, match="STDR rewards"):
        diagnose_reward.diagnose(dense)


def test_policy_rollouts_become_hard_negatives(tiny_model, pick_place_dataset, tmp_path):
    """record_policy writes the policy's rollouts (camera and size of its reward model, truth labels);
    train_reward --negatives trains on the failed ones; diagnose_reward scores with the new model."""
    from recipes import diagnose_reward, record_policy, train_reward
    from stdr_data.info import dataset_summary

    run = train_ppo.main([*TINY, "--reward", "stdr", "--reward-checkpoint", str(tiny_model[0]), "--vec", "dummy",
                          "--out", str(tmp_path)])
    rec = record_policy.main([str(run), "--episodes", "2", "--out", str(tmp_path / "rollouts"), "--no-progress"])
    summary = dataset_summary(rec)
    assert summary["episodes_by_kind"] == {"policy": 2} and summary["cameras"] == {"corner": [64, 64]}
    assert summary["frames"] == 40, "episodes end at the run's horizon (20) when they fail"
    with pytest.raises(FileExistsError):
        record_policy.main([str(run), "--episodes", "2", "--out", str(tmp_path / "rollouts"), "--no-progress"])
    common = ["--dataset", str(pick_place_dataset), "--labels", "truth", "--camera", "corner", "--window", "4",
              "--steps", "5", "--no-consistency", "--device", "cpu", "--cache-dir", str(tiny_model[3])]
    hard = train_reward.main([*common, "--negatives", str(rec), "--out", str(tmp_path / "hard")])
    report = json.loads((hard / "train_report.json").read_text())
    assert report["extra_negative_episodes"] == 2 and str(rec) in report["extra_negatives"]
    with pytest.raises(SystemExit, match="128px|64px"):
        train_reward.main([*common, "--image-size", "128", "--negatives", str(rec), "--out", str(tmp_path / "x")])
    rows = diagnose_reward.main([str(run), "--episodes", "1", "--reward-checkpoint", str(hard)])
    assert rows[0]["length"] == 20 and (run / "diagnose_last_hard.json").exists()
