"""Diffusion Policy through LeRobot's own training entry point on the expert demos, evaluated in the
simulator with LeRobot's saved processors (tiny sizes: a couple of training steps)."""

from __future__ import annotations

import json

import pytest

from recipes import table, train_dp


def test_dp_trains_with_lerobot_and_evaluates_in_sim(button_dataset, tmp_path):
    out = tmp_path / "dp" / "button-press-v3"
    result = train_dp.main(["--dataset", str(button_dataset), "--out", str(out), "--steps", "2", "--batch-size", "2",
                            "--backbone-weights", "none", "--inference-steps", "2", "--device", "cpu",
                            "--down-dims", "32", "64",
                            "--eval-episodes", "1", "--horizon", "3"])
    cmd = (out / "lerobot_train_command.txt").read_text()
    assert "--policy.type=diffusion" in cmd and "--dataset.episodes=[0,1]" in cmd, "experts only"
    config = json.loads((out / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["down_dims"] == [32, 64] and config["noise_scheduler_type"] == "DDIM"
    assert (out / "train" / "checkpoints" / "last" / "pretrained_model" / "policy_preprocessor.json").exists()
    assert result["reward"] == "dp" and result["mean_length"] == 3 and result["success_rate"] == 0.0
    assert json.loads((out / "policy_eval_best.json").read_text())["task"] == "button-press-v3"
    rows = table.main([str(tmp_path), "--out", str(tmp_path / "t1"), "--unavailable", "vip", "liv"])
    assert rows == [{"method": "dp", "task": "button-press-v3", "mean": 0.0, "std": 0.0, "seeds": 1}]
    md = (tmp_path / "t1.md").read_text()
    assert "| VIP | weights not available here |" in md and "| LIV | weights not available here |" in md
    with pytest.raises(SystemExit, match="--eval-only"):
        train_dp.main(["--dataset", str(button_dataset), "--out", str(out), "--steps", "2"])
    # an interrupted run continues from its last checkpoint, up to the new step count
    train_dp.main(["--dataset", str(button_dataset), "--out", str(out), "--steps", "3", "--resume",
                   "--eval-episodes", "1", "--horizon", "2"])
    assert (out / "train" / "checkpoints" / "000003").is_dir() and (out / "train" / "checkpoints" / "000002").is_dir()
    again = train_dp.main(["--dataset", str(button_dataset), "--out", str(out), "--eval-only", "--eval-episodes", "1",
                           "--horizon", "2"])
    assert again["steps"] == 3, "an evaluation reports the steps the policy was trained for"
