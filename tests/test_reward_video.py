"""The real-video reward comparison on DROID clips: STDR (a tiny checkpoint) and VIP/LIV (random
weights, explicitly) over successful clips and the failures built from them."""

from __future__ import annotations

import json

import numpy as np

from recipes import eval_reward_video
from stdr_models.goal_reward import GoalRewardConfig, GoalRewardModel
from tests.test_sources_video_lerobot import DROID, needs_droid


@needs_droid
def test_reward_video_comparison(tiny_model, tmp_path):
    goals = {}
    for method, goal in (("vip", "image"), ("liv", "text")):
        cfg = GoalRewardConfig(method=method, camera="main", image_size=64, random_init=True, goal=goal,
                               instruction="Close the rice cooker" if goal == "text" else None)
        model = GoalRewardModel(cfg)
        model.goal.normal_()
        goals[method] = model.save_pretrained(tmp_path / method)
    clips = ["close_05.mp4"]  # the shortest (ResNet-50s at 224x224 on a CPU)
    summary = eval_reward_video.main(["--checkpoint", str(tiny_model[0]), "--videos", str(DROID), "--clips", *clips,
                                      "--vip", str(goals["vip"]), "--liv", str(goals["liv"]), "--device", "cpu",
                                      "--out", str(tmp_path / "out")])
    assert set(summary) == {"STDR", "VIP", "LIV"}
    for s in summary.values():
        assert s["clips"] == clips
        assert 0.0 <= s["final_success_mean"] <= 1.0 and 0.0 <= s["final_failure_mean"] <= 1.0
        assert -1.0 <= s["voc_success_mean"] <= 1.0 and 0.0 <= s["auroc_final"] <= 1.0
        assert set(s["per_clip"]) == {"close_05.mp4", "close_05.mp4 truncated", "close_05.mp4 reversed"}
        finals = [c["final"] for c in s["per_clip"].values()]
        assert np.isclose(s["final_success_mean"], s["per_clip"]["close_05.mp4"]["final"]) and max(finals) <= 1.0
    assert (tmp_path / "out" / "reward_video.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "out" / "reward_video.json").read_text())
    assert np.isclose(saved["VIP"]["voc_success_mean"], summary["VIP"]["voc_success_mean"])
