"""Reward forms (paper, capped, potential) and online stage hysteresis: the arithmetic, the scripted
hover-vs-finish check under the recipe's absorbing success and SB3's bootstrapping at truncation,
and the forms through the real online reward in real MetaWorld envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

from stdr_models.reward_forms import (
    RewardShaper,
    StageHysteresis,
    check_reward_form,
    flip_rate,
    form_reward,
    hysteresis_stages,
    stage_flips,
)
from stdr_models.wrappers import AbsorbingSuccess

GAMMA = 0.99


def test_form_arithmetic():
    v = torch.tensor([0.0, 0.25, 1.0, 0.75])
    success = torch.tensor([False, False, False, True])
    prev = torch.tensor([0.5, 0.25, 0.5, 0.75])
    r, phi = form_reward("paper", v, success, prev, gamma=GAMMA)
    assert r.tolist() == [0.0, 0.25, 1.0, 1.0]
    r, _ = form_reward("capped", v, success, prev, gamma=GAMMA, cap=0.4)
    assert r.tolist() == pytest.approx([0.0, 0.1, 0.4, 1.0])
    r, phi = form_reward("potential", v, success, prev, gamma=GAMMA)
    # gamma Phi(s') - Phi(s); success: 1 + gamma * 0 - Phi(s) (the absorbing state's potential is 0)
    assert r.tolist() == pytest.approx([-0.5, 0.25 * GAMMA - 0.25, GAMMA - 0.5, 1.0 - 0.75])
    assert phi.tolist() == [0.0, 0.25, 1.0, 0.0]
    with pytest.raises(ValueError, match="--reward-form"):
        check_reward_form("hinge")
    with pytest.raises(ValueError, match="--reward-cap"):
        check_reward_form("capped", cap=1.0)
    with pytest.raises(ValueError, match="--stage-hysteresis"):
        check_reward_form("paper", hysteresis=0)


def test_potential_telescopes_per_env_with_resets():
    """Each env's discounted shaping sums to gamma^T Phi(s_T) - Phi(s_0), resets per env included."""
    rng = np.random.default_rng(0)
    shaper = RewardShaper(2, "potential", gamma=GAMMA)
    values = rng.uniform(0, 1, (30, 2)).astype(np.float32)
    shaper.reset(None, torch.tensor([0.3, 0.6]))
    start = {0: (0, 0.3), 1: (0, 0.6)}
    ret = {0: 0.0, 1: 0.0}
    for t in range(30):
        r = shaper(torch.from_numpy(values[t]))
        for i in (0, 1):
            t0, phi0 = start[i]
            ret[i] += GAMMA ** (t - t0) * float(r[i])
            if (i == 0 and t == 11) or t == 29:  # env 0 ends an episode at t = 11 (truncated there)
                T = t - t0 + 1
                assert ret[i] == pytest.approx(GAMMA**T * values[t, i] - phi0, abs=1e-5)
                if t == 11:
                    shaper.reset([0], torch.tensor([0.1]))
                    start[0], ret[0] = (12, 0.1), 0.0
    # an env reset without a primed frame: the first frame's value stands for Phi(s_0)
    shaper.reset([1])
    r = shaper(torch.tensor([0.2, 0.8]))
    assert float(r[1]) == pytest.approx((GAMMA - 1) * 0.8, abs=1e-6)


class ScriptedValueEnv(gym.Env):
    """A scripted agent's episode: info carries the learned reward's value of each step and the
    success flag; truncation at the horizon (TimeLimit)."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def __init__(self, values: list[float], success_at: int | None) -> None:
        self.values, self.success_at = values, success_at

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {"value": 0.0}

    def step(self, action):
        self.t += 1
        success = self.success_at is not None and self.t >= self.success_at
        info = {"value": self.values[min(self.t, len(self.values) - 1)], "success": success}
        return np.zeros(1, np.float32), 0.0, success, False, info


class FormReward(VecEnvWrapper):
    """The reward form on the scripted values, as STDRVecEnvReward applies it to the model's."""

    def __init__(self, venv, form: str, cap: float) -> None:
        super().__init__(venv)
        self.shaper = RewardShaper(venv.num_envs, form, gamma=GAMMA, cap=cap)

    def reset(self):
        obs = self.venv.reset()
        self.shaper.reset(None, torch.tensor([i["value"] for i in self.venv.reset_infos]))
        return obs

    def step_wait(self):
        obs, _, dones, infos = self.venv.step_wait()
        value = torch.tensor([i["value"] for i in infos], dtype=torch.float32)
        success = torch.tensor([bool(i.get("success")) for i in infos])
        rewards = self.shaper(value, success).numpy()
        for i in np.flatnonzero(dones):
            self.shaper.reset([i], torch.tensor([self.venv.reset_infos[i]["value"]]))
        return obs, rewards, dones, infos


def episode_value(form: str, success_at: int | None, *, ramp: int = 50, horizon: int = 200, cap: float = 0.5) -> float:
    """The discounted return of one scripted episode through the form and the recipe's AbsorbingSuccess,
    with SB3's bootstrapping at truncation (r_T += gamma V(s_T)); V of a hovering state is the value of
    hovering there forever (what a converged critic learns for the hovering policy)."""
    values = [min(t / ramp, 1.0) for t in range(horizon + 2)]  # last stage, p -> 1 after `ramp` steps
    env = gym.wrappers.TimeLimit(ScriptedValueEnv(values, success_at), horizon)
    venv = AbsorbingSuccess(FormReward(DummyVecEnv([lambda: env]), form, cap), GAMMA)
    venv.reset()
    ret, t = 0.0, 0
    while True:
        _, r, done, info = venv.step(np.zeros((1, 1), np.float32))
        reward = float(r[0])
        if done[0] and info[0].get("TimeLimit.truncated"):
            hover = form_reward(form, torch.tensor([1.0]), torch.tensor([False]), torch.tensor([1.0]), gamma=GAMMA,
                                cap=cap)[0].item()
            reward += GAMMA * hover / (1 - GAMMA)
        ret += GAMMA**t * reward
        t += 1
        if done[0]:
            return ret


def test_hovering_at_the_last_stage_is_worth_less_than_finishing():
    """The issue's trap: under `paper` hovering at 'last stage, p = 1' is worth 1/(1-gamma), as much as
    finishing and more than finishing late; `capped` and `potential` rank finishing strictly higher."""
    forms = ("paper", "capped", "potential")
    hover = {f: episode_value(f, None) for f in forms}  # reaches the last stage at step 50, stays there
    finish = {f: episode_value(f, 51) for f in forms}  # the same path, then success
    late = {f: episode_value(f, 150) for f in forms}  # the same path, 100 steps of hovering, then success
    assert hover["paper"] >= finish["paper"] - 1e-3, "the paper form's trap: hovering as good as finishing"
    assert hover["paper"] > late["paper"]
    for f in ("capped", "potential"):
        assert hover[f] < late[f] < finish[f], f
    # a finish by a path the reward model does not see (value 0 until success at step 150): potential
    # still prefers it to hovering (its return is the sparse one); capped only for a small enough c
    slow = {f: episode_value(f, 150, ramp=10**9) for f in forms}
    assert hover["potential"] < slow["potential"]
    assert hover["capped"] > slow["capped"], "capped (c = 0.5) does not protect a slow, unseen path"
    assert episode_value("capped", None, cap=0.2) < episode_value("capped", 150, ramp=10**9, cap=0.2)


def test_stage_hysteresis():
    pred = [0, 1, 0, 1, 1, 1, 1, 2, 1, 2, 2, 2, 0, 3, 3, 3]
    assert hysteresis_stages(pred, 1).tolist() == pred
    # m = 3: a higher stage after 3 consecutive predictions; regressions at once
    assert hysteresis_stages(pred, 3).tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 2, 0, 0, 0, 3]
    # a pending run over mixed higher stages is paid at its lowest stage
    assert hysteresis_stages([0, 2, 3, 1, 3], 3).tolist() == [0, 0, 0, 1, 1]
    assert stage_flips(pred) == 8 and flip_rate(pred) == pytest.approx(8 / 15)
    assert stage_flips(hysteresis_stages(pred, 3)) == 4
    h = StageHysteresis(2, 2)
    s, p = h(torch.tensor([1, 0]), torch.tensor([0.5, 0.25]))
    assert s.tolist() == [0, 0] and p.tolist() == [0.0, 0.25], "pending: the paid stage's last progress"
    s, p = h(torch.tensor([1, 0]), torch.tensor([0.75, 0.5]))
    assert s.tolist() == [1, 0] and p.tolist() == [0.75, 0.5]
    h.reset([0])
    assert h.stage.tolist() == [0, 0]


@pytest.mark.parametrize("form", ["paper", "potential"])
def test_forms_through_the_online_reward(tiny_model, form):
    """make_vec_env's STDR reward in real MetaWorld envs: `paper` is the model's own reward; under
    `potential` each step pays gamma Phi(s') - Phi(s) of the values the model gave, resets included."""
    from stdr_models.envs import EnvSpec, make_vec_env

    spec = EnvSpec("metaworld", "pick-place-v3", horizon=5)
    venv, stdr = make_vec_env(spec, "stdr", n_envs=2, seed=3, checkpoint=tiny_model[0], device="cpu",
                              vec="dummy", reward_form=form, gamma=GAMMA, stage_hysteresis=1)
    venv.reset()
    prev = stdr.shaper.potential.clone()
    rng = np.random.default_rng(0)
    for _ in range(8):
        _, rewards, dones, infos = venv.step(rng.uniform(-1, 1, (2, 4)).astype(np.float32))
        value = stdr.last_value
        if form == "paper":
            np.testing.assert_allclose(rewards, value.numpy(), atol=1e-6)
            if not dones.any():  # the model's own reward on the same windows
                np.testing.assert_allclose(stdr.model.score(stdr._window).reward.numpy(), value.numpy(), atol=1e-6)
        else:
            np.testing.assert_allclose(rewards, GAMMA * value.numpy() - prev.numpy(), atol=1e-5)
        prev = stdr.shaper.potential.clone()  # after a done: the reset frame's Phi(s_0)
        if dones.any():
            assert all(i["TimeLimit.truncated"] for i, d in zip(infos, dones, strict=True) if d)
    venv.close()


def test_train_ppo_records_the_form_and_refuses_it_for_env_rewards(tiny_model, tmp_path):
    import json

    from recipes import train_ppo
    from tests.test_ppo import TINY

    run = train_ppo.main([*TINY, "--total-steps", "128", "--reward", "stdr", "--reward-checkpoint", str(tiny_model[0]),
                          "--vec", "dummy", "--reward-form", "capped", "--reward-cap", "0.3", "--stage-hysteresis", "3",
                          "--out", str(tmp_path)])
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["reward_form"], cfg["reward_cap"], cfg["stage_hysteresis"]) == ("capped", 0.3, 3)
    assert train_ppo.load_args(run).reward_form == "capped"
    old = cfg | {"run_dir": str(tmp_path / "old")}
    del old["reward_form"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(old))
    assert train_ppo.load_args(tmp_path / "old").reward_form == "paper", "runs from before the forms: paper"
    with pytest.raises(ValueError, match="learned rewards"):
        train_ppo.main([*TINY, "--reward", "dense", "--reward-form", "potential", "--out", str(tmp_path / "d")])
    with pytest.raises(ValueError, match="--reward-form"):
        train_ppo.main([*TINY, "--reward", "stdr", "--reward-form", "hinge", "--out", str(tmp_path / "e")])
    assert not (tmp_path / "e").exists(), "a bad form is refused before the run folder is made"


def test_eval_reward_reports_stage_flips_with_and_without_hysteresis(tiny_model):
    from recipes.eval_reward import evaluate
    from stdr_models.online import STDRReward

    model = STDRReward.from_pretrained(tiny_model[0], device="cpu").model
    episodes = tiny_model[1]
    report, scores = evaluate(model, episodes, "cpu")
    flips = report["stage_flips"]
    experts = [e for e in episodes if e.kind == "expert"]
    for m in (1, 3):
        want = np.mean([stage_flips(hysteresis_stages(scores[e.episode]["stage"], m)) for e in experts])
        assert flips["expert"][f"m{m}"]["flips_per_episode"] == pytest.approx(want)
    assert flips["expert_truth_flips_per_episode"] == pytest.approx(np.mean([stage_flips(e.truth_stage)
                                                                             for e in experts]))
