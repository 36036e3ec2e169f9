"""ManiSkill 3: scripted experts on privileged state, truth stages, a tiny conversion into a LeRobot
dataset (real SAPIEN, rendering with lavapipe). Skipped, with the reason, without the maniskill
extra or a Vulkan driver SAPIEN accepts."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from stdr_data.sources import maniskill as ms

if importlib.util.find_spec("mani_skill") is None:
    pytest.skip("the maniskill extra is not installed (pip install -e '.[maniskill]')", allow_module_level=True)

VULKAN_OK, VULKAN_WHY = ms.vulkan_status()
needs_vulkan = pytest.mark.skipif(not VULKAN_OK, reason=f"no Vulkan driver for SAPIEN: {VULKAN_WHY}")


@pytest.mark.parametrize("task", ["PullCube-v1", "PushCube-v1", "PickCube-v1"])
def test_scripted_expert_succeeds_with_monotone_complete_truth(task):
    """State only (nothing rendered): the expert solves 3 seeds and passes through every truth stage
    in order; a policy that does nothing stays in stage 0."""
    from stdr_data.stages import StageTracker
    from stdr_data.stages.maniskill import ManiSkillProbeReader, stage_spec

    env = ms.make_env(task, obs_mode="state", backend="cpu")
    u = env.unwrapped
    spec, probes, expert = stage_spec(task), ManiSkillProbeReader(u, task), ms.ScriptedExpert(task)
    for seed in range(3):
        env.reset(seed=seed)
        expert.reset()
        tracker = StageTracker(spec)
        stages, success = [tracker.reset(probes.read(after_reset=True))], False
        for _ in range(50):
            _, reward, _, _, info = env.step(expert.act(probes.read())[None])
            stages.append(tracker.update(probes.read()))
            assert 0.0 <= float(reward[0]) <= 1.0, "normalized dense reward"
            if bool(info["success"][0]):
                success = True
                break
        assert success, f"{task} seed {seed}: the scripted expert failed"
        assert np.all(np.diff(stages) >= 0) and set(stages) == set(range(spec.num_stages)), stages
    env.reset(seed=0)
    tracker = StageTracker(spec)
    tracker.reset(probes.read(after_reset=True))
    for _ in range(10):
        env.step(np.zeros((1, 4), np.float32))
        assert tracker.update(probes.read()) == 0
    env.close()


@pytest.fixture(scope="module")
def pick_dataset(tmp_path_factory):
    """PickCube-v1: 2 experts + 1 random rollout at 64x64 (real SAPIEN rendering)."""
    from stdr_data.convert import convert_maniskill

    if not VULKAN_OK:
        pytest.skip(f"no Vulkan driver for SAPIEN: {VULKAN_WHY}")
    cfg = ms.ManiSkillConfig("PickCube-v1", size=64, negative_length=10, backend="cpu")
    return convert_maniskill(cfg, tmp_path_factory.mktemp("ms") / "pick", episodes=2, negatives=1, progress=False,
                             background_writer=False)


def test_tiny_conversion_is_a_lerobot_dataset_with_truth(pick_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from stdr_data.info import dataset_summary

    s = dataset_summary(pick_dataset)
    assert s["platform"] == "maniskill" and s["episodes_by_kind"] == {"expert": 2, "random": 1}
    assert s["cameras"] == {"base_camera": [64, 64]} and s["fps"] == 20
    assert s["stage_names"] == ["reach", "grasp", "move"] and s["grasp_stage"] == 1
    assert s["expert_success_rate"] == 1.0
    ds = LeRobotDataset("local/pick", root=pick_dataset)
    frame = ds[0]
    assert tuple(frame["observation.images.base_camera"].shape) == (3, 64, 64)
    assert float(frame["observation.images.base_camera"].std()) > 0.01, "a rendered image, not a blank one"
    assert frame["action"].shape[-1] == 4
    stages = np.asarray(ds.hf_dataset["truth.stage_index"]).reshape(-1)
    episodes = np.asarray(ds.hf_dataset["episode_index"]).reshape(-1)
    for ep in (0, 1):
        labels = stages[episodes == ep]
        assert np.all(np.diff(labels) >= 0) and set(labels) == {0, 1, 2}, "experts go through every stage"
    grasp = np.asarray(ds.hf_dataset["truth.grasp"]).reshape(-1)
    assert grasp[episodes == 0].any() and not grasp[episodes == 2].all()


@pytest.mark.parametrize("reward", ["dense", "stdr"])
def test_ppo_on_maniskill(reward, pick_dataset, tmp_path):
    """recipes.train_ppo --env maniskill: ManiSkill's PPO settings, 50-step episodes; the STDR reward
    scores the env's own sensor frames (a tiny checkpoint trained on the converted dataset)."""
    from recipes import train_ppo, train_reward

    flags = ["--env", "maniskill", "--task", "PickCube-v1", "--reward", reward, "--total-steps", "128",
             "--n-envs", "2", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--eval-every", "128",
             "--eval-episodes", "1", "--vec", "dummy", "--device", "cpu", "--no-progress", "--out", str(tmp_path)]
    if reward == "stdr":
        ckpt = train_reward.main(["--dataset", str(pick_dataset), "--labels", "truth", "--window", "4", "--steps", "5",
                                  "--no-consistency", "--device", "cpu", "--out", str(tmp_path / "ckpt")])
        flags += ["--reward-checkpoint", str(ckpt)]
    run = train_ppo.main(flags)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["horizon"] == 50 and cfg["gamma"] == 0.8 and cfg["n_epochs"] == 1, "explicit flags win"
    rows = train_ppo.read_eval_csv(run / "eval.csv")
    assert [r["steps"] for r in rows] == [128] and rows[0]["eval_mean_length"] <= 50
    assert 0.0 <= rows[0]["eval_truth_stage"] <= 2.0
    assert np.isfinite(rows[0]["stdr_mean_stage"]) == (reward == "stdr")


def test_vulkan_status_names_the_missing_driver(tmp_path, monkeypatch):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    monkeypatch.setattr(ms, "ICD_DIRS", (tmp_path,))
    ok, why = ms.vulkan_status()
    assert not ok and "no Vulkan driver" in why and "bookworm-backports" in why
    (tmp_path / "lvp_icd.json").write_text('{"ICD": {"library_path": "libvulkan_lvp.so"}}')
    monkeypatch.setattr(ms, "_mesa_version", lambda: 22)
    ok, why = ms.vulkan_status()
    assert not ok and "Mesa 22" in why
    with pytest.raises(ms.VulkanUnavailable, match="Mesa >= 25"):
        ms.ensure_vulkan()
    monkeypatch.setattr(ms, "_mesa_version", lambda: 25)
    assert ms.vulkan_status()[0]
