"""Franka Kitchen: a tiny Minari dataset written by minari's own DataCollector on the real
FrankaKitchen-v1, converted by replaying its states into a LeRobot dataset with truth stages; the
scripted experts on the real simulator; the dense reward."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

if importlib.util.find_spec("minari") is None or importlib.util.find_spec("jax") is None:
    pytest.skip("the kitchen extra is not installed (pip install -e '.[kitchen]')", allow_module_level=True)

DATASET_ID = "stdr-test/kitchen-tiny-v0"

# Written in a subprocess: minari reads MINARI_DATASETS_PATH when it is imported.
WRITER = r"""
import sys
import gymnasium as gym, gymnasium_robotics, numpy as np
from minari import DataCollector
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES
gym.register_envs(gymnasium_robotics)
env = DataCollector(gym.make("FrankaKitchen-v1", tasks_to_complete=["microwave", "kettle"], max_episode_steps=12))
# episode 0 completes the microwave only (a failure); episode 1 completes both at step 4 (a success)
for ep, done in enumerate([["microwave"], ["microwave", "kettle"]]):
    env.reset(seed=ep)
    for t in range(12):
        if t == 4:
            for task in done:  # put the objects at their goal: what a demo would have done
                env.unwrapped.data.qpos[OBS_ELEMENT_INDICES[task]] = OBS_ELEMENT_GOALS[task]
        _, _, term, trunc, _ = env.step(np.zeros(9))
        if term or trunc:
            break
env.create_dataset(dataset_id=sys.argv[1], algorithm_name="scripted", code_permalink="none", author="stdr",
                   author_email="none", description="stdr test")
"""


@pytest.fixture(scope="module")
def minari_store(tmp_path_factory):
    store = tmp_path_factory.mktemp("minari")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(store)}
    subprocess.run([sys.executable, "-c", WRITER, DATASET_ID], env=env, check=True, capture_output=True)
    return store


def test_minari_round_trip_with_truth_stages(minari_store, tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from stdr_data.cli import main
    from stdr_data.info import dataset_summary

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_store))
    out = tmp_path / "kitchen"
    assert main(["convert", "kitchen", "--minari", DATASET_ID, "--out", str(out), "--size", "64", "--no-progress"]) == 0
    s = dataset_summary(out)
    assert s["platform"] == "kitchen"
    assert s["stage_names"] == ["reach microwave", "microwave", "reach kettle", "kettle"]
    assert s["episodes_by_kind"] == {"failure": 1, "expert": 1}, "episodes that do not finish are failures"
    assert s["cameras"] == {"overview": [64, 64]} and s["fps"] == 12
    ds = LeRobotDataset("local/kitchen", root=out)
    stages = np.asarray(ds.hf_dataset["truth.stage_index"]).reshape(-1)
    success = np.asarray(ds.hf_dataset["next.success"]).reshape(-1)
    episodes = np.asarray(ds.hf_dataset["episode_index"]).reshape(-1)
    # episode 0: the microwave is at its goal from the 6th observation on (set before the 5th step):
    # moved and done at once, so the kettle's reach begins there
    assert stages[episodes == 0].tolist() == [0] * 5 + [2] * 7 and not success[episodes == 0].any()
    # episode 1: both done by the 5th step, which ends the episode: its last frame is the success
    assert stages[episodes == 1].tolist() == [0] * 5 and success[episodes == 1].tolist() == [False] * 4 + [True]
    frame = ds[0]
    assert frame["observation.state"].shape[-1] == 59 and frame["action"].shape[-1] == 9
    assert float(frame["observation.images.overview"].std()) > 0.05, "the kitchen rendered, not a blank image"
    assert main(["convert", "kitchen", "--minari", DATASET_ID, "--out", str(out), "--no-progress"]) == 2, \
        "an existing output is never clobbered silently"


def test_missing_dataset_and_tasks_are_clear_errors(tmp_path, monkeypatch, capsys):
    from stdr_data.cli import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert main(["convert", "kitchen", "--minari", "D4RL/kitchen/complete-v2", "--out", str(tmp_path / "o")]) == 2
    assert "minari download D4RL/kitchen/complete-v2" in capsys.readouterr().err
    assert main(["convert", "kitchen", "--minari", "x", "--tasks", "toaster", "--out", str(tmp_path / "o")]) == 2
    assert "toaster" in capsys.readouterr().err


def test_stage_rules_follow_frankakitchen_completion():
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    from stdr_data.stages.kitchen import completed, stage_spec

    qpos = np.zeros(30)
    tasks = ("microwave", "kettle", "light switch")
    assert completed(qpos, tasks) == 0
    qpos[OBS_ELEMENT_INDICES["kettle"]] = OBS_ELEMENT_GOALS["kettle"]
    assert completed(qpos, tasks) == 0, "sub-tasks count in order"
    qpos[OBS_ELEMENT_INDICES["microwave"]] = OBS_ELEMENT_GOALS["microwave"] + 0.2  # within BONUS_THRESH (0.3)
    assert completed(qpos, tasks) == 2
    spec = stage_spec(tasks)
    assert spec.names == ("reach microwave", "microwave", "reach kettle", "kettle", "reach light switch",
                          "light switch")
    start = np.zeros(30)
    moved = start.copy()
    moved[OBS_ELEMENT_INDICES["microwave"]] = -0.05  # the door opened a little: reach is over, not the task
    assert [e(moved, start) for e in spec.entries[:2]] == [True, False]
    assert not spec.entries[0](start, start)


def test_dense_reward_rises_on_a_scripted_approach():
    """Differential IK moves the end effector to the microwave handle: the dense reward rises; with
    the door at its goal the first sub-task is done, the stage advances and the reward passes 1/K."""
    import mujoco
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    from stdr_data.sources.kitchen import KitchenController
    from stdr_models.envs import EnvSpec

    env = EnvSpec("kitchen", "microwave,kettle", horizon=80).make(truth=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (59,) and info["truth_stage"] == 0
    m, d = env.env.model, env.env.data
    control = KitchenController(env.env)
    handle = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "microhandle_site")].copy()
    target = handle + np.array([0.0, -0.12, 0.0])  # in front of the handle
    rewards = [env.dense_reward()]
    for _ in range(60):
        _, r, terminated, truncated, info = env.step(control.action(target, 1.0))
        rewards.append(r)
    assert np.linalg.norm(control.position - target) < 0.01, "gravity feed-forward: no sag"
    assert rewards[-1] > rewards[0] + 0.05 and min(rewards) >= 0.0 and max(rewards) < 0.5
    d.qpos[OBS_ELEMENT_INDICES["microwave"]] = OBS_ELEMENT_GOALS["microwave"]
    _, r, _, _, info = env.step(np.zeros(9))
    assert info["truth_stage"] == 2 and r >= 0.5 and not info["is_success"]
    assert env.render_camera("overview", 32).shape == (32, 32, 3)
    env.close()


def test_scripted_experts_convert_with_complete_truth_stages(tmp_path):
    """The scripted light-switch then slide-cabinet expert succeeds; its truth stages run through all
    four stages in order; random rollouts are stored as negatives; `info` reports the experts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from stdr_data.cli import main
    from stdr_data.info import dataset_summary

    out = tmp_path / "kitchen-scripted"
    assert main(["convert", "kitchen", "--tasks", "light switch,slide cabinet", "--episodes", "1", "--negatives", "1",
                 "--negative-length", "8", "--size", "32", "--out", str(out), "--no-progress"]) == 0
    s = dataset_summary(out)
    assert s["stage_names"] == ["reach light switch", "light switch", "reach slide cabinet", "slide cabinet"]
    assert s["episodes_by_kind"] == {"expert": 1, "random": 1} and s["expert_success_rate"] == 1.0
    ds = LeRobotDataset("local/kitchen", root=out)
    episodes = np.asarray(ds.hf_dataset["episode_index"]).reshape(-1)
    stages = np.asarray(ds.hf_dataset["truth.stage_index"]).reshape(-1)[episodes == 0]
    success = np.asarray(ds.hf_dataset["next.success"]).reshape(-1)[episodes == 0]
    assert np.all(np.diff(stages) >= 0) and sorted(set(stages.tolist())) == [0, 1, 2, 3]
    assert success[-1] and not success[: np.argmax(stages == 3)].any()
    assert (episodes == 1).sum() == 8


def test_scripted_microwave_expert_and_unsupported_tasks():
    from stdr_data.sources.kitchen import KitchenScriptedConfig, KitchenScriptedSource

    with KitchenScriptedSource(KitchenScriptedConfig(tasks=("microwave",), size=16)) as source:
        ep = source.expert_episode(0, 0)
        assert ep.succeeded and ep.truth_stage[0] == 0 and ep.truth_stage[-1] == 1 and len(ep) < 150
        other = source.expert_episode(0, 1)
        assert not np.allclose(other.state[0], ep.state[0]), "episodes start from different arm poses"
    with pytest.raises(ValueError, match="no scripted kitchen expert for \\['kettle'\\]"):
        KitchenScriptedSource(KitchenScriptedConfig(tasks=("kettle",)))


def test_ppo_on_the_kitchen_and_its_rollouts_recorded(tmp_path):
    """recipes.train_ppo --env kitchen with the dense reward; record_policy writes the policy's
    rollouts through the scripted source (overview camera, truth stages, kind "policy")."""
    from recipes import record_policy, train_ppo
    from stdr_data.info import dataset_summary

    run = train_ppo.main(["--env", "kitchen", "--task", "microwave", "--reward", "dense", "--total-steps", "64",
                          "--n-envs", "1", "--n-steps", "32", "--batch-size", "32", "--n-epochs", "1",
                          "--eval-every", "64", "--eval-episodes", "1", "--horizon", "10", "--vec", "dummy",
                          "--device", "cpu", "--no-progress", "--out", str(tmp_path)])
    rows = train_ppo.read_eval_csv(run / "eval.csv")
    assert [r["steps"] for r in rows] == [64] and rows[0]["eval_mean_length"] == 10
    rec = record_policy.main([str(run), "--episodes", "1", "--size", "32", "--out", str(tmp_path / "rollouts"),
                              "--no-progress"])
    s = dataset_summary(rec)
    assert s["episodes_by_kind"] == {"policy": 1} and s["cameras"] == {"overview": [32, 32]} and s["frames"] == 10
    assert s["stage_names"] == ["reach microwave", "microwave"]
