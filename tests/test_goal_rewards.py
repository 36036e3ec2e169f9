"""VIP and LIV baselines: official architectures and checkpoint layouts (random weights, explicitly),
reward arithmetic, TCL fine-tuning, the build recipe and PPO with them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stdr_models.goal_encoders import LIVEncoder, VIPEncoder, WeightsUnavailable, build_goal_encoder
from stdr_models.goal_reward import GoalReward, GoalRewardConfig, GoalRewardModel, tcl_finetune

FRAMES = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)

# key names of the official checkpoints (torchvision ResNet-50 + fc for VIP; OpenAI CLIP RN50 for LIV)
OFFICIAL_KEYS = {
    "vip": ["module.convnet.conv1.weight", "module.convnet.layer4.2.bn3.running_var", "module.convnet.fc.weight"],
    "liv": ["module.model.visual.conv1.weight", "module.model.visual.attnpool.positional_embedding",
            "module.model.visual.layer4.2.bn3.running_var", "module.model.token_embedding.weight",
            "module.model.positional_embedding", "module.model.transformer.resblocks.11.mlp.c_proj.weight",
            "module.model.ln_final.weight", "module.model.text_projection", "module.model.logit_scale"],
}


def official_checkpoint(method: str, path, seed: int = 1):
    """A checkpoint file laid out like the official ones: {"vip"|"liv": DataParallel state dict}."""
    enc = build_goal_encoder(method, random_init=True, seed=seed)
    state = (enc if method == "vip" else enc.model).state_dict()
    prefix = "module." if method == "vip" else "module.model."
    torch.save({method: {prefix + k: v for k, v in state.items()}, "optimizer": {}}, path)
    return enc


@pytest.mark.parametrize("method", ["vip", "liv"])
def test_official_layout_loads_and_reproduces_the_encoder(method, tmp_path):
    src = official_checkpoint(method, tmp_path / "model.pt")
    ckpt = torch.load(tmp_path / "model.pt", weights_only=False)[method]
    assert all(k in ckpt for k in OFFICIAL_KEYS[method])
    if method == "vip":
        assert ckpt["module.convnet.fc.weight"].shape == (1024, 2048)
    loaded = build_goal_encoder(method, weights=tmp_path / "model.pt")
    other = build_goal_encoder(method, random_init=True, seed=2)
    with torch.no_grad():
        a, b, c = (m(torch.from_numpy(FRAMES)) for m in (src, loaded, other))
    assert a.shape == (2, 1024)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c), "the weights came from the file"
    assert all(not p.requires_grad for p in loaded.parameters())
    if method == "liv":
        assert loaded.encode_text(["open the drawer"]).shape == (1, 1024)


def test_missing_or_foreign_weights_are_clear_errors(tmp_path):
    with pytest.raises(WeightsUnavailable, match="pytorch.s3.amazonaws.com/models/rl/vip"):
        build_goal_encoder("vip", weights=tmp_path / "nope.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="no 'liv' entry"):
        build_goal_encoder("liv", weights=tmp_path / "other.pt")
    torch.save({"vip": {"convnet.conv1.weight": torch.zeros(1)}}, tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="module."):
        build_goal_encoder("vip", weights=tmp_path / "bare.pt")


@pytest.mark.parametrize("method", ["vip", "liv"])
def test_reward_arithmetic(method):
    model = GoalRewardModel(GoalRewardConfig(method=method, camera="corner", image_size=64, random_init=True))
    model.goal.copy_(model.embed(FRAMES[:1])[0] * 0.5)
    reward = GoalReward(model, num_envs=2)
    reward.reset()
    r0 = reward(FRAMES, np.array([False, False]))
    rng = np.random.default_rng(1)
    f1 = np.clip(FRAMES.astype(int) + rng.integers(-40, 40, FRAMES.shape), 0, 255).astype(np.uint8)
    r1 = reward(f1, np.array([False, True]))
    e0, e1, g = model.embed(FRAMES), model.embed(f1), model.goal
    if method == "vip":  # change in negative distance to the goal; 0 on an episode's first frame
        np.testing.assert_allclose(r0, 0.0, atol=1e-6)
        expected = float(-torch.linalg.norm(e1[0] - g) + torch.linalg.norm(e0[0] - g))
    else:  # cosine similarity to the goal
        np.testing.assert_allclose(r0, torch.nn.functional.cosine_similarity(e0, g[None]).numpy(), rtol=1e-5)
        expected = float(torch.nn.functional.cosine_similarity(e1[:1], g[None])[0])
    assert r1[0] == pytest.approx(expected, rel=1e-4, abs=1e-5)
    assert r1[1] == 1.0, "1.0 on success"


@pytest.mark.parametrize("method", ["vip", "liv"])
def test_reward_forms(method):
    """potential: success + gamma Phi(s') - Phi(s) with Phi = the method's score (the primed reset frame's
    for s_0); capped: LIV only, c * max(cos, 0)."""
    model = GoalRewardModel(GoalRewardConfig(method=method, camera="corner", image_size=64, random_init=True))
    model.goal.copy_(model.embed(FRAMES[:1])[0] * 0.5)
    rng = np.random.default_rng(1)
    f1 = np.clip(FRAMES.astype(int) + rng.integers(-40, 40, FRAMES.shape), 0, 255).astype(np.uint8)
    v0, v1 = model.value(model.embed(FRAMES)), model.value(model.embed(f1))
    pot = GoalReward(model, num_envs=2, form="potential", gamma=0.9)
    pot.reset()
    pot.prime([0, 1], FRAMES)
    r = pot(f1, np.array([False, True]))
    np.testing.assert_allclose(r, [0.9 * float(v1[0]) - float(v0[0]), 1.0 - float(v0[1])], rtol=1e-4, atol=1e-5)
    if method == "vip":
        with pytest.raises(ValueError, match="capped"):
            GoalReward(model, num_envs=2, form="capped")
    else:
        capped = GoalReward(model, num_envs=2, form="capped", cap=0.5)
        capped.reset()
        r = capped(f1, np.array([False, True]))
        assert r[0] == pytest.approx(0.5 * max(float(v1[0]), 0.0), abs=1e-6) and r[1] == 1.0


def test_tcl_pulls_neighbours_together():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 60)[:, None]
    eps = [torch.tensor(np.hstack([np.sin(3 * t + k), np.cos(3 * t + k)]) @ rng.normal(size=(2, 32))
                        + 0.05 * rng.normal(size=(60, 32)), dtype=torch.float32) for k in range(3)]
    model = GoalRewardModel(GoalRewardConfig(method="vip", camera="c", image_size=64, random_init=True, head_dim=16))
    model.head = torch.nn.Linear(32, 16)
    losses = tcl_finetune(model, eps, steps=60, batch_size=32)
    assert np.mean(losses[-10:]) < np.mean(losses[:10])


def test_recipe_builds_a_goal_reward_and_ppo_trains_on_it(button_dataset, tmp_path):
    from recipes import train_goal_reward, train_ppo

    out = train_goal_reward.main(["--method", "vip", "--dataset", str(button_dataset), "--out", str(tmp_path / "vip"),
                                  "--random-init", "--tcl-steps", "5", "--head-dim", "32", "--stride", "4",
                                  "--device", "cpu"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"] == "vip" and cfg["head_dim"] == 32 and cfg["image_size"] == 64
    reward = GoalReward.from_pretrained(out, device="cpu", num_envs=2)
    assert float(reward.model.goal.abs().sum()) > 0
    with pytest.raises(SystemExit, match="--overwrite"):
        train_goal_reward.main(["--method", "vip", "--dataset", str(button_dataset), "--out", str(out),
                                "--random-init"])
    run = train_ppo.main(["--task", "button-press-v3", "--reward", "vip", "--reward-checkpoint", str(out),
                          "--total-steps", "64", "--n-envs", "2", "--n-steps", "32", "--batch-size", "32",
                          "--n-epochs", "1", "--eval-every", "64", "--eval-episodes", "1", "--horizon", "20",
                          "--device", "cpu", "--vec", "dummy", "--out", str(tmp_path / "runs"), "--no-progress"])
    rows = train_ppo.read_eval_csv(run / "eval.csv")
    assert [r["steps"] for r in rows] == [64] and np.isfinite(rows[0]["train_mean_return"])
    with pytest.raises(ValueError, match="is a vip reward, not liv"):
        train_ppo.main(["--task", "button-press-v3", "--reward", "liv", "--reward-checkpoint", str(out),
                        "--out", str(tmp_path / "runs2"), "--no-progress"])


def test_liv_text_goal_needs_an_instruction():
    with pytest.raises(ValueError, match="instruction"):
        GoalRewardConfig(method="liv", camera="c", image_size=64, goal="text")
    with pytest.raises(ValueError, match="liv"):
        GoalRewardConfig(method="vip", camera="c", image_size=64, goal="text", instruction="x")
    assert isinstance(build_goal_encoder("liv", random_init=True), LIVEncoder)
    assert isinstance(build_goal_encoder("vip", random_init=True), VIPEncoder)
