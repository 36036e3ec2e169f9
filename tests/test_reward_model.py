"""The STDR reward model: invariants of each part, and train -> save -> load -> online reward on a tiny
real MetaWorld dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stdr_models.configuration_stdr import STDRConfig
from stdr_models.modeling_stdr import STDRRewardModel
from stdr_models.training import CLIP, _clip_indices, stage_progress

D = 1280


def _cfg(**kw) -> STDRConfig:
    base = dict(stage_names=["reach", "grasp", "move", "place"], grasp_stage=1, window=4, device="cpu")
    return STDRConfig(**{**base, **kw})


def _windows(n=16, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(n, 4, D)).astype(np.float32))


def test_config_validation():
    with pytest.raises(ValueError, match="grasp_stage"):
        _cfg(grasp_stage=3)
    with pytest.raises(ValueError, match="cannot both be off"):
        _cfg(use_stage=False, use_progress=False)
    with pytest.raises(ValueError, match="encoder"):
        _cfg(encoder="vgg")


def test_reward_is_finite_in_unit_interval_and_one_on_success():
    model = STDRRewardModel(_cfg()).eval()
    w = _windows()
    out = model.score(w * 100)  # far out of distribution: still finite and bounded
    assert torch.isfinite(out.reward).all() and (out.reward >= 0).all() and (out.reward <= 1).all()
    success = torch.zeros(16, dtype=torch.bool)
    success[::3] = True
    r = model.score(w, success).reward
    assert (r[success] == 1.0).all() and (r[~success] < 1.0).all()


def test_vae_gate_resets_to_stage_zero():
    model = STDRRewardModel(_cfg(delta=0.0)).eval()  # every window is out of distribution
    with torch.no_grad():
        model.discriminator.head.bias[:] = torch.tensor([0.0, 0.0, 0.0, 50.0])  # would say "place"
    out = model.score(_windows())
    assert (out.raw_stage == 3).all() and (out.stage == 0).all()
    assert (out.reward <= 1 / 4 + 1e-6).all()


def test_grasp_gate_blocks_advancing_past_the_grasp_stage():
    cfg = _cfg(delta=1e9)
    model = STDRRewardModel(cfg).eval()
    with torch.no_grad():
        model.discriminator.head.bias[:] = torch.tensor([0.0, 0.0, 0.0, 50.0])
        model.grasp[-1].bias[:] = -50.0  # no grasp
    assert (model.score(_windows()).stage == 1).all()
    with torch.no_grad():
        model.grasp[-1].bias[:] = 50.0  # stable grasp: may advance
    assert (model.score(_windows()).stage == 3).all()
    model.config.use_grasp_gate = False
    with torch.no_grad():
        model.grasp[-1].bias[:] = -50.0
    assert (model.score(_windows()).stage == 3).all()


def test_film_changes_progress_with_the_stage():
    model = STDRRewardModel(_cfg()).eval()
    feats = _windows(8)[:, -1]
    p0, _ = model.progress(feats, torch.zeros(8, dtype=torch.long))
    p2, _ = model.progress(feats, torch.full((8,), 2))
    assert (p0 - p2).abs().max() > 1e-3


def test_ablation_switches():
    stage_only = STDRRewardModel(_cfg(use_progress=False, delta=1e9)).eval()
    r = stage_only.score(_windows()).reward * 4
    assert torch.allclose(r, r.round()), "stage-only rewards are multiples of 1/K"
    progress_only = STDRRewardModel(_cfg(use_stage=False)).eval()
    out = progress_only.score(_windows())
    assert (out.stage == 0).all() and progress_only.k_eff == 1


def test_progress_targets_and_rewind_clips():
    np.testing.assert_allclose(stage_progress(np.array([0, 0, 0, 1, 2, 2])), [0, 0.5, 1, 1, 0, 1])
    stage = np.repeat([0, 1], 30)
    targets = stage_progress(stage)
    rng = np.random.default_rng(0)
    saw_backward = False
    for _ in range(50):
        idx = _clip_indices(rng, stage, rewind=True)
        assert len(idx) == CLIP and len(set(stage[idx])) == 1  # one stage per clip
        d = np.diff(targets[idx])
        if (d < 0).any():
            saw_backward = True
            first_down = int(np.argmax(d < 0))
            assert (d[:first_down] > 0).all() and (d[first_down:] <= 0).all()  # forward, then backward
    assert saw_backward
    fwd = _clip_indices(rng, stage, rewind=False)
    assert (np.diff(targets[fwd]) >= 0).all()


# -- end to end on a real (tiny) dataset ---------------------------------------------------------
def test_checkpoint_layout_and_calibration(tiny_model):
    path, _, report, _ = tiny_model
    assert (path / "config.json").exists() and (path / "model.safetensors").exists()
    assert report["database_size"] == sum(len(e) for e in tiny_model[1] if e.kind == "expert")
    assert report["delta"] >= 2 * report["vae_error_expert_q99"] > 0


def test_training_survives_features_constant_on_the_experts(tiny_model):
    """A feature channel that never fires on the demos but does on the negatives (seen on ManiSkill's
    fixed camera) must not blow the normalisation up: every loss stays finite, delta too."""
    import dataclasses

    from stdr_models.modeling_stdr import load_config
    from stdr_models.training import train_stdr

    path, eps, _, _ = tiny_model
    edited = []
    for e in eps:
        feats = {v: f.copy() for v, f in e.feats.items()}
        for f in feats.values():
            f[:, :8] = 0.0 if e.kind == "expert" else 50.0
        edited.append(dataclasses.replace(e, feats=feats))
    model, report = train_stdr(load_config(path), edited, steps=5, progress=False)
    assert all(np.isfinite(v) for h in report["history"] for v in h.values())
    assert np.isfinite(report["delta"]) and torch.isfinite(model.feat_std).all()


def test_online_reward_matches_batch_scoring_and_is_deterministic(tiny_model, pick_place_dataset):
    from stdr_data.annotate.frames import DatasetFrames
    from stdr_models.features import windows
    from stdr_models.online import STDRReward

    path, eps, _, _ = tiny_model
    frames = DatasetFrames(pick_place_dataset, "corner")
    ep0, ep2 = frames.fetch(0, list(range(frames.length(0)))), frames.fetch(2, list(range(frames.length(2))))
    n = min(len(ep0), len(ep2))
    online = STDRReward.from_pretrained(path, device="cpu", num_envs=2)
    rewards = np.stack([online(np.stack([ep0[t], ep2[t]])) for t in range(n)])
    assert rewards.shape == (n, 2) and np.isfinite(rewards).all() and (rewards >= 0).all() and (rewards <= 1).all()
    model = online.model
    feats = model.encoder().encode(np.stack(ep0[:n]))
    batch = model.score(torch.from_numpy(windows(feats, model.config.window))).reward.numpy()
    np.testing.assert_allclose(rewards[:, 0], batch, atol=1e-5)
    again = STDRReward.from_pretrained(path, device="cpu", num_envs=2)
    np.testing.assert_array_equal(np.stack([again(np.stack([ep0[t], ep2[t]])) for t in range(n)]), rewards)
    # reset(): env 1 starts over, its window refills with the next frame
    online.reset([1])
    r = online(np.stack([ep0[0], ep0[0]]), success=np.array([False, True]))
    assert r[1] == 1.0 and online.last.stage.shape == (2,)


def test_loading_with_a_mismatched_configuration_is_an_error(tiny_model, tmp_path):
    from stdr_models.modeling_stdr import load_config

    path, *_ = tiny_model
    cfg = load_config(path)
    cfg.stage_names = ["a", "b"]
    cfg.grasp_stage = None
    with pytest.raises(ValueError, match="does not fit"):
        STDRRewardModel.from_pretrained(path, config=cfg)
    with pytest.raises(ValueError, match="is not an STDR checkpoint: no model.safetensors"):
        STDRRewardModel.from_pretrained(tmp_path, config=load_config(path))


def test_lerobot_registry_and_compute_reward(tiny_model, pick_place_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.rewards.factory import make_reward_model, make_reward_model_config

    path, *_ = tiny_model
    cfg = make_reward_model_config("stdr", stage_names=["a", "b"], device="cpu")
    assert isinstance(cfg, STDRConfig) and cfg.type == "stdr"
    loaded_cfg = make_reward_model_config("stdr", pretrained_path=str(path), device="cpu",
                                          stage_names=["reach", "grasp", "move", "place"], grasp_stage=1,
                                          camera="corner", image_size=64, window=4)
    model = make_reward_model(loaded_cfg)
    assert isinstance(model, STDRRewardModel)
    fps = 80
    deltas = {"observation.images.corner": [i / fps for i in loaded_cfg.observation_delta_indices]}
    ds = LeRobotDataset("x", root=pick_place_dataset, delta_timestamps=deltas)
    item = ds[10]
    batch = {k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)}
    r = model.compute_reward(batch)
    assert r.shape == (1,) and 0.0 <= float(r) <= 1.0


def test_lerobot_processors_resize_for_the_model(tiny_model, pick_place_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.rewards.factory import make_reward_pre_post_processors

    from stdr_models.modeling_stdr import load_config

    path, *_ = tiny_model
    cfg = load_config(path)
    cfg.device = "cpu"
    cfg.image_size = 48  # a model input smaller than the dataset's 64x64 frames
    pre, _ = make_reward_pre_post_processors(cfg)
    item = LeRobotDataset("x", root=pick_place_dataset)[3]
    out = pre({k: v for k, v in item.items() if k.startswith("observation.")})
    img = out["observation.images.corner"]
    assert img.shape == (1, 3, 48, 48)
    assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0


def test_forward_trains_on_lerobot_batches(tiny_model, pick_place_dataset):
    """`forward(batch) -> (loss, logs)` as LeRobot training loops call it: a few optimiser steps on
    real dataset windows lower the loss, and the heads get gradients (the trunk stays frozen)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    path, *_ = tiny_model
    model = STDRRewardModel.from_pretrained(path)
    cfg = model.config
    deltas = {"observation.images.corner": [i / 80 for i in cfg.observation_delta_indices]}
    ds = LeRobotDataset("x", root=pick_place_dataset, delta_timestamps=deltas)
    items = [ds[i] for i in (0, 15, 30, 45)]
    keys = {"observation.images.corner": "observation.images.corner", "stage_index": "truth.stage_index",
            "grasp": "truth.grasp"}  # an unannotated dataset: truth as the labels
    batch = {k: torch.stack([it[src] for it in items]) for k, src in keys.items()}
    model.train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for _ in range(5):
        loss, logs = model(batch)
        assert set(logs) == {"stage_ce", "vae", "grasp_bce"} and torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        assert next(model.discriminator.parameters()).grad is not None
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < losses[0]
    assert all(p.grad is None for p in model.encoder().parameters())
