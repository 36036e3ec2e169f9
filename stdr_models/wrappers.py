"""STDR as the reward of Gymnasium envs and SB3 vectorised envs.

- `CameraFrameWrapper` (inside each env, also inside SubprocVecEnv workers) renders the camera the
  reward model was trained on with the one tuned MuJoCo renderer and puts it in
  `info["stdr_frame"]` after every step (and reset). `CameraFeatureWrapper` also runs the frozen
  image trunk there and sends `info["stdr_features"]` instead: with SubprocVecEnv the encoder, the
  costly part of the reward, then runs in parallel across the env workers.
- `STDRVecEnvReward` (an SB3 `VecEnvWrapper`) scores all envs' frames in one batch in the main
  process and replaces the rewards. With SB3's auto-reset, the frame in a finished env's info is
  its terminal frame: it is scored, then that env's window is reset.
- `STDRRewardWrapper` does the same for a single Gymnasium env.
Success comes from `info["success"]` (MetaWorld) or `info["is_success"]`; the env's own reward is
kept in `info["env_reward"]`.
"""

from __future__ import annotations

import time
from collections import defaultdict

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from stdr_models.online import STDRReward

FRAME_KEY = "stdr_frame"
FEATURES_KEY = "stdr_features"


# Seconds spent in this process (an env worker) per part of a step, for recipes.bench_rl's breakdown.
TIMINGS: defaultdict[str, float] = defaultdict(float)


def info_success(info: dict) -> bool:
    return bool(info.get("success", info.get("is_success", False)))


class StepTimer(gym.Wrapper):
    """Outermost wrapper of a benchmarked env: its step/reset time (TIMINGS["step"]) and counts;
    `stdr_timings()` (through SB3's env_method) returns this worker's TIMINGS."""

    def reset(self, **kwargs):
        t0 = time.perf_counter()
        out = self.env.reset(**kwargs)
        TIMINGS["step"] += time.perf_counter() - t0
        TIMINGS["resets"] += 1
        return out

    def step(self, action):
        t0 = time.perf_counter()
        out = self.env.step(action)
        TIMINGS["step"] += time.perf_counter() - t0
        TIMINGS["steps"] += 1
        return out

    def stdr_timings(self, reset: bool = False) -> dict[str, float]:
        out = dict(TIMINGS)
        if reset:
            TIMINGS.clear()
        return out


class VecWaitTimer(VecEnvWrapper):
    """Right above the env workers of a benchmarked VecEnv: the main process's seconds waiting for them."""

    def __init__(self, venv) -> None:
        super().__init__(venv)
        self.wait = 0.0

    def reset(self):
        return self.venv.reset()

    def step_async(self, actions) -> None:
        t0 = time.perf_counter()
        self.venv.step_async(actions)
        self.wait += time.perf_counter() - t0

    def step_wait(self):
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.wait += time.perf_counter() - t0
        return out


class CameraFrameWrapper(gym.Wrapper):
    """Adds the rendered camera frame (uint8 HxWx3, upright) to `info` on reset and every step,
    drawn with the render profile the reward model was trained on (stdr_data.render)."""

    def __init__(self, env: gym.Env, camera: str, size: int, profile: str = "full") -> None:
        from stdr_data.render import check_profile

        super().__init__(env)
        self.camera, self.size, self.profile = camera, size, check_profile(profile)
        base = env.unwrapped
        if profile != "full" and (hasattr(base, "render_camera") or not hasattr(base, "fullpath")):
            raise ValueError(f"render profile {profile!r} is available for MetaWorld envs only; "
                             f"{type(base).__name__} renders the full profile")
        self._renderer = None

    def _frame(self) -> np.ndarray:
        from stdr_data.render import CameraRenderer

        t0 = time.perf_counter()
        base = self.env.unwrapped
        if hasattr(base, "render_camera"):  # envs that render their own cameras (ManiSkill, Franka Kitchen)
            frame = base.render_camera(self.camera, self.size)
        else:
            if self._renderer is None:  # created in the process that steps the env (GL contexts are per process)
                self._renderer = CameraRenderer(base.model, [self.camera], self.size, self.size, profile=self.profile,
                                                xml_path=getattr(base, "fullpath", None))
            frame = self._renderer.render(base.data)[self.camera]
        TIMINGS["render"] += time.perf_counter() - t0
        return frame

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info[FRAME_KEY] = self._frame()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info[FRAME_KEY] = self._frame()
        return obs, reward, terminated, truncated, info

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        return super().close()


class CameraFeatureWrapper(CameraFrameWrapper):
    """Renders the camera and encodes it with the reward model's frozen trunk inside the env (the
    SubprocVecEnv worker): `info["stdr_features"]` (D,) float32 instead of the frame."""

    def __init__(self, env: gym.Env, camera: str, size: int, *, encoder: str, pretrained: bool,
                 image_size: int, threads: int = 1, profile: str = "full", runtime: str = "auto") -> None:
        super().__init__(env, camera, size, profile)
        self.encoder_args = (encoder, pretrained)
        self.image_size, self.threads, self.runtime = image_size, threads, runtime
        self._encoder = None

    def _features(self) -> np.ndarray:
        import torch

        from stdr_models.online import resize_frames

        frame = resize_frames(self._frame()[None], self.image_size)
        t0 = time.perf_counter()
        if self._encoder is None:  # built in the worker that steps the env
            from stdr_models.encoders import frame_encoder

            torch.set_num_threads(self.threads)
            self._encoder = frame_encoder(self.encoder_args[0], pretrained=self.encoder_args[1],
                                          image_size=self.image_size, runtime=self.runtime, threads=self.threads)
            t0 = time.perf_counter()  # building the trunk is start-up, not encoding
        feats = self._encoder(torch.from_numpy(np.ascontiguousarray(frame)))[0]
        feats = feats if isinstance(feats, np.ndarray) else feats.numpy()
        TIMINGS["encode"] += time.perf_counter() - t0
        return feats

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info[FEATURES_KEY] = self._features()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info[FEATURES_KEY] = self._features()
        return obs, reward, terminated, truncated, info


class STDRRewardWrapper(gym.Wrapper):
    """Single Gymnasium env: the reward becomes STDR's (the env must carry a CameraFrameWrapper)."""

    def __init__(self, env: gym.Env, reward: STDRReward) -> None:
        super().__init__(env)
        if reward.num_envs != 1:
            raise ValueError("STDRRewardWrapper scores one env: build the STDRReward with num_envs=1")
        self.stdr = reward

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.stdr.reset()
        if FRAME_KEY in info:
            self.stdr.prime([0], info[FRAME_KEY][None])
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if FRAME_KEY not in info:
            raise KeyError("no camera frame in info: wrap the env in CameraFrameWrapper first")
        info["env_reward"] = reward
        r = self.stdr(info[FRAME_KEY][None], np.array([info_success(info)]))
        return obs, float(r[0]), terminated, truncated, info




class STDRVecEnvReward(VecEnvWrapper):
    """SB3 vectorised env whose rewards are STDR's, batched over the envs (any reward with the same
    online interface works: reset / prime / __call__(frames, success), e.g. the VIP/LIV baselines)."""

    def __init__(self, venv, reward: STDRReward) -> None:
        super().__init__(venv)
        if reward.num_envs != venv.num_envs:
            raise ValueError(f"the STDRReward was built for {reward.num_envs} envs, the VecEnv has {venv.num_envs}")
        self.stdr = reward

    def _reset_frames(self, env_ids) -> None:
        """Seed the windows of freshly reset envs with their reset frames (SB3 keeps reset infos)."""
        infos = getattr(self.venv, "reset_infos", None) or []
        self.stdr.reset(env_ids)
        for key, prime in ((FEATURES_KEY, "prime_features"), (FRAME_KEY, "prime")):
            ids = [i for i in env_ids if i < len(infos) and key in infos[i]]
            if ids:
                getattr(self.stdr, prime)(ids, np.stack([infos[i].pop(key) for i in ids]))

    def reset(self):
        obs = self.venv.reset()
        self._reset_frames(list(range(self.num_envs)))
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        key = FEATURES_KEY if FEATURES_KEY in infos[0] else FRAME_KEY
        batch = []
        for i, info in enumerate(infos):
            if key not in info:
                raise KeyError(f"env {i}: no {key!r} in info: wrap each env in CameraFrameWrapper "
                               "(or CameraFeatureWrapper, the same for all envs)")
            batch.append(info.pop(key))  # the terminal frame for a finished env (SB3 auto-reset)
            info["env_reward"] = float(rewards[i])
        success = np.array([info_success(info) for info in infos])
        batch = np.stack(batch)
        t0 = time.perf_counter()
        if key == FRAME_KEY and isinstance(self.stdr, STDRReward):  # one encoder call for the batch of envs
            batch = self.stdr.encode(self.stdr.check_frames(batch))
            t1 = time.perf_counter()
            TIMINGS["main_encode"] += t1 - t0
            t0 = t1
        if key == FRAME_KEY and not isinstance(self.stdr, STDRReward):  # VIP/LIV: frames in, rewards out
            stdr = self.stdr(batch, success)
        else:
            stdr = self.stdr.score_features(batch, success)
        TIMINGS["main_heads"] += time.perf_counter() - t0
        if dones.any():
            self._reset_frames(np.flatnonzero(dones).tolist())
        return obs, stdr.astype(np.float32), dones, infos


class TaskReward(gym.Wrapper):
    """The env's own rewards on the common [0, 1] scale: `sparse` = the success indicator, `dense` =
    the env's shaped reward divided by its `reward_scale` (the paper's Human-Dense), 1.0 on success."""

    def __init__(self, env: gym.Env, kind: str) -> None:
        super().__init__(env)
        if kind not in ("sparse", "dense"):
            raise ValueError(f"TaskReward kind must be 'sparse' or 'dense', got {kind!r}")
        self.kind = kind
        self.scale = float(getattr(env.unwrapped, "reward_scale", getattr(env, "reward_scale", 1.0)))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["env_reward"] = float(reward)
        success = info_success(info)
        if self.kind == "sparse":
            r = float(success)
        else:
            r = 1.0 if success else float(np.clip(reward / self.scale, 0.0, 1.0))
        return obs, r, terminated, truncated, info


class AbsorbingSuccess(VecEnvWrapper):
    """Pays a successful terminal step the return of staying in success forever, 1/(1-gamma).

    Episodes end at success. With a dense reward in [0, 1], a single 1.0 at the end would make
    hovering just short of success worth more than succeeding (~0.99/(1-gamma) vs 1.0), so
    policies learn to avoid finishing; treating success as an absorbing state with reward 1 removes
    that trap for every reward type alike. The success step's reward (1.0, or 1 - Phi(s) under the
    potential form, stdr_models.reward_forms) gets 1/(1-gamma) - 1 added: it is the first step of
    the absorbing state's stream of 1s."""

    def __init__(self, venv, gamma: float) -> None:
        super().__init__(venv)
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        self.bonus = 1.0 / (1.0 - gamma)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for i in np.flatnonzero(dones):
            if info_success(infos[i]) and not infos[i].get("TimeLimit.truncated", False):
                rewards[i] += self.bonus - 1.0
        return obs, rewards, dones, infos
