"""STDR as the reward of Gymnasium and SB3 vectorised MetaWorld envs, auto-reset included."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from stdr_models.online import STDRReward
from stdr_models.wrappers import FRAME_KEY, CameraFrameWrapper, STDRRewardWrapper, STDRVecEnvReward


def make_env(horizon: int = 12):
    def thunk():
        import metaworld  # noqa: F401

        env = gym.make("Meta-World/MT1", env_name="pick-place-v3", max_episode_steps=horizon)
        return CameraFrameWrapper(env, "corner", 64)

    return thunk


def test_gym_wrapper_scores_rendered_frames(tiny_model):
    path = tiny_model[0]
    env = STDRRewardWrapper(make_env()(), STDRReward.from_pretrained(path, device="cpu"))
    obs, info = env.reset(seed=0)
    assert info[FRAME_KEY].shape == (64, 64, 3)
    rewards = []
    for _ in range(5):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        rewards.append(r)
        assert "env_reward" in info
    assert all(0.0 <= r <= 1.0 for r in rewards)
    env.close()


@pytest.mark.parametrize("vec", ["dummy", "subproc"])
def test_vec_wrapper_under_auto_reset(tiny_model, vec):
    """The terminal frame is scored, then that env's window restarts from its reset frame."""
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    path = tiny_model[0]
    cls = DummyVecEnv if vec == "dummy" else SubprocVecEnv
    kwargs = {} if vec == "dummy" else {"start_method": "spawn"}
    venv = cls([make_env(5), make_env(8)], **kwargs)  # env 0 finishes first
    stdr = STDRReward.from_pretrained(path, device="cpu", num_envs=2)
    env = STDRVecEnvReward(venv, stdr)
    env.seed(0)
    env.reset()
    done_seen = False
    for _ in range(7):
        obs, rewards, dones, infos = env.step(np.stack([env.action_space.sample() for _ in range(2)]))
        assert rewards.shape == (2,) and ((rewards >= 0) & (rewards <= 1)).all()
        assert all("env_reward" in i and FRAME_KEY not in i for i in infos)
        w = stdr._window
        if dones[0]:
            done_seen = True
            assert "terminal_observation" in infos[0] and not dones[1]
            assert torch.allclose(w[0], w[0, :1].expand_as(w[0])), "env 0 restarts from its reset frame"
            assert not torch.allclose(w[1], w[1, :1].expand_as(w[1])), "env 1 keeps its history"
    assert done_seen
    env.close()


def test_encoding_in_the_workers_gives_the_same_rewards(tiny_model):
    """SubprocVecEnv workers that render and encode (CameraFeatureWrapper) score exactly like frames
    sent to the main process, auto-resets included."""
    from stdr_models.envs import EnvSpec, make_vec_env
    from stdr_models.wrappers import FEATURES_KEY

    spec = EnvSpec("metaworld", "pick-place-v3", horizon=6)
    runs = {}
    for encode in (False, True):
        venv, stdr = make_vec_env(spec, "stdr", n_envs=2, seed=5, checkpoint=tiny_model[0], device="cpu",
                                  encode_in_workers=encode)
        venv.reset()
        rng = np.random.default_rng(0)
        out = []
        for _ in range(9):
            _, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (2, 4)).astype(np.float32))
            assert all(FEATURES_KEY not in i and FRAME_KEY not in i for i in infos)
            out.append((rewards.copy(), dones.copy(), stdr.last.stage.numpy().copy()))
        venv.close()
        runs[encode] = out
    for (r0, d0, s0), (r1, d1, s1) in zip(runs[False], runs[True], strict=True):
        assert (d0 == d1).all() and (s0 == s1).all()
        np.testing.assert_allclose(r0, r1, atol=1e-5)
