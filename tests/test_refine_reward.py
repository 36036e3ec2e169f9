"""recipes.refine_reward end to end at tiny sizes: PPO chunk -> recorded rollouts -> the failures the
reward model scores high kept as negatives -> retrained reward model; resumable, rounds kept."""

from __future__ import annotations

import json

import pytest

from recipes import refine_reward, train_ppo


def test_refinement_rounds_resume_and_keep_their_artefacts(tiny_model, pick_place_dataset, tmp_path):
    out = tmp_path / "refine"
    common = ["--out", str(out), "--chunk-steps", "128", "--eval-every", "128", "--rollouts", "2",
              "--score-threshold", "0.0", "--reward-steps", "5", "--no-consistency", "--window", "4",
              "--device", "cpu", "--cache-dir", str(tiny_model[3]), "--no-progress"]
    first = [*common, "--task", "pick-place-v3", "--dataset", str(pick_place_dataset), "--reward-checkpoint",
             str(tiny_model[0]), "--rounds", "1", "--ppo-flags",
             "--n-envs 2 --n-steps 64 --batch-size 64 --n-epochs 1 --eval-episodes 1 --horizon 20 --vec dummy"]
    refine_reward.main(first)
    state = json.loads((out / "refine.json").read_text())
    assert state["done"] == ["0:ppo", "0:record", "0:select", "0:retrain"]
    sel = json.loads((out / "round0" / "selected.json").read_text())
    assert sel["failed"] == sum(not e["success"] for e in sel["episodes"]) and sel["kept"] == sel["failed"]
    assert (out / "round0" / "reward" / "model.safetensors").exists()
    report = json.loads((out / "round0" / "reward" / "train_report.json").read_text())
    assert report["extra_negative_episodes"] == sel["kept"]
    with pytest.raises(SystemExit, match="--resume"):
        refine_reward.main(first)
    refine_reward.main(["--out", str(out), "--resume", "--rounds", "2"])
    state = json.loads((out / "refine.json").read_text())
    assert len(state["done"]) == 8 and state["args"]["rounds"] == 2
    rows0 = train_ppo.read_eval_csv(out / "round0" / "eval.csv")
    rows1 = train_ppo.read_eval_csv(out / "round1" / "eval.csv")
    assert rows0[-1]["steps"] < rows1[-1]["steps"] and len(rows1) > len(rows0), "one agent, its curve grows"
    cfg = json.loads((out / "ppo" / "config.json").read_text())
    assert cfg["reward_checkpoint"] == str(out / "round0" / "reward"), "round 1 trains on round 0's model"
    assert (out / "round1" / "reward" / "config.json").exists()
