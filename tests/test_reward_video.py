"""The real-video reward comparison on DROID clips: STDR (a tiny checkpoint) and VIP/LIV (random
weights, explicitly) over successful clips and the failures built from them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recipes import eval_reward_video, real_video_folds
from stdr_data.cli import main as cli_main
from stdr_models.goal_reward import GoalRewardConfig, GoalRewardModel
from tests.test_sources_video_lerobot import DROID, needs_droid, two_clips  # noqa: F401 (fixture)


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
        vocs = {label: c["voc"] for label, c in s["per_clip"].items()}
        for kind in ("truncated", "reversed"):  # one success against one failure of each kind
            ahead = vocs["close_05.mp4"] - vocs[f"close_05.mp4 {kind}"]
            assert s["by_failure_kind"][kind]["auroc_voc"] == (1.0 if ahead > 0 else 0.0 if ahead < 0 else 0.5)
        assert np.isclose(s["auroc_voc"], np.mean([s["by_failure_kind"][k]["auroc_voc"] for k in ("truncated",
                                                                                                 "reversed")]))
    flips = summary["STDR"]["stage_flips"]  # on the full clip, as paid with and without hysteresis
    clip = flips["per_clip"]["close_05.mp4"]
    assert 0 <= clip["m1"] < clip["frames"] and flips["m1"]["flips_per_episode"] == clip["m1"]
    assert flips["m3"]["flips_per_episode"] == clip["m3"]
    assert flips["m1"]["flips_per_frame"] == pytest.approx(clip["m1"] / (clip["frames"] - 1))
    assert (tmp_path / "out" / "reward_video.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "out" / "reward_video.json").read_text())
    assert np.isclose(saved["VIP"]["voc_success_mean"], summary["VIP"]["voc_success_mean"])


@needs_droid
def test_leave_one_clip_out(two_clips, tmp_path):  # noqa: F811 (fixture)
    folder, index = two_clips
    data = tmp_path / "droid"
    assert cli_main(["convert", "video", "--videos", str(folder), "--index", str(index), "--out", str(data),
                     "--size", "64"]) == 0
    assert cli_main(["annotate", str(data), "--annotator", "changepoint", "--k", "3", "--max-frames", "16"]) == 0
    out = tmp_path / "loo"
    argv = ["--dataset", str(data), "--videos", str(folder), "--out", str(out), "--window", "4", "--steps", "15",
            "--no-consistency", "--device", "cpu", "--cache-dir", str(tmp_path / "cache")]
    summary = real_video_folds.main(argv)
    clips = ["close_05.mp4", "pick_11.mp4"]
    assert summary["STDR"]["clips"] == clips
    assert set(summary["STDR"]["per_clip"]) == {f"{c}{s}" for c in clips for s in ("", " truncated", " reversed")}
    for ep, clip in enumerate(clips):  # each clip scored by the model trained on the other one only
        report = json.loads((out / "folds" / clip.removesuffix(".mp4") / "train_report.json").read_text())
        assert report["held_out_episode"] == ep and report["episodes"] == 1
    assert (out / "reward_video.png").exists() and (out / "reward_video.json").exists()
    # A finished fold is reused: a second run trains nothing and gives the same figures.
    stamp = (out / "folds" / "close_05" / "model.safetensors").stat().st_mtime_ns
    again = real_video_folds.main(argv)
    assert (out / "folds" / "close_05" / "model.safetensors").stat().st_mtime_ns == stamp
    assert np.isclose(again["STDR"]["auroc_final"], summary["STDR"]["auroc_final"])
    with pytest.raises(SystemExit, match="no episodes of clips"):
        real_video_folds.main([*argv, "--clips", "open_00.mp4"])
    with pytest.raises(SystemExit, match="not both"):
        eval_reward_video.main(["--checkpoint", str(out / "folds" / "close_05"), "--checkpoint-per-clip",
                                str(out / "folds"), "--videos", str(folder)])
    (out / "folds" / "pick_11" / "config.json").unlink()
    with pytest.raises(SystemExit, match="no checkpoint for pick_11.mp4"):
        eval_reward_video.main(["--checkpoint-per-clip", str(out / "folds"), "--videos", str(folder)])
