"""ManiSkill 3 (SAPIEN) scripted experts and random rollouts, recorded with ground-truth stages and grasps.

The experts read privileged state (cube, goal and TCP poses) and drive the Panda with ManiSkill's
`pd_ee_delta_pos` controller (action = end-effector displacement, 1.0 = 10 cm, and the gripper):
ManiSkill's own motion-planning solutions need mplib, which requires numpy < 2 and crashes with
numpy 2. Each episode resets with its own seed (ManiSkill seeds the initial configuration from
`reset(seed=...)`), so episodes are independent of each other and `--resume` is exact.

Rendering needs Vulkan. Without a GPU that is Mesa's lavapipe, and SAPIEN rejects Debian 12's
(Mesa 22); Mesa >= 25 (`mesa-vulkan-drivers` from bookworm-backports) works. `ensure_vulkan` points
the Vulkan loader at lavapipe when no GPU driver is present and explains what to install when the
driver is too old. The CPU simulation backend is used here, ManiSkill's GPU backend when CUDA is.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from stdr_data.sources.episode import Episode
from stdr_data.sources.simulator import EpisodeLength, SeedStream, SimulatorSource
from stdr_data.stages import StageSpec, StageTracker
from stdr_data.stages.maniskill import ManiSkillProbe, ManiSkillProbeReader, check_task, stage_spec

PLATFORM = "maniskill"
ROBOT_TYPE = "panda"
CAMERA = "base_camera"  # the tasks' sensor camera
CONTROL_MODE = "pd_ee_delta_pos"
ICD_DIRS = (Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d"))
MIN_MESA = 25
INSTALL_HINT = ("as root: echo 'deb http://deb.debian.org/debian bookworm-backports main' > "
                "/etc/apt/sources.list.d/backports.list && apt-get update && "
                "apt-get install -y -t bookworm-backports mesa-vulkan-drivers")


class VulkanUnavailable(RuntimeError):
    """No Vulkan driver SAPIEN can render with."""


def _mesa_version() -> int | None:
    """Major version of the installed Mesa Vulkan drivers (Debian/Ubuntu packaging), None if unknown."""
    if shutil.which("dpkg-query") is None:
        return None
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "mesa-vulkan-drivers"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    version = out.stdout.strip()
    if out.returncode != 0 or not version:
        return None
    try:
        return int(version.split(":")[-1].split(".")[0])
    except ValueError:
        return None


def _vulkan_driver() -> tuple[bool, str, Path | None]:
    """(usable, reason, the lavapipe manifest to point Vulkan at when that is the driver to use)."""
    if os.environ.get("VK_ICD_FILENAMES") and all(Path(p).exists() for p in os.environ["VK_ICD_FILENAMES"].split(":")):
        return True, f"VK_ICD_FILENAMES={os.environ['VK_ICD_FILENAMES']}", None
    icds = [p for d in ICD_DIRS if d.is_dir() for p in sorted(d.glob("*.json"))]
    gpu = [p for p in icds if "nvidia" in p.name]
    if gpu:
        return True, f"GPU driver {gpu[0]}", None
    lvp = [p for p in icds if p.name.startswith("lvp")]
    if not lvp:
        return False, f"no Vulkan driver (lavapipe, Mesa >= {MIN_MESA}) is installed; {INSTALL_HINT}", None
    mesa = _mesa_version()
    if mesa is not None and mesa < MIN_MESA:
        why = f"lavapipe is Mesa {mesa}, which SAPIEN rejects; it needs Mesa >= {MIN_MESA}; {INSTALL_HINT}"
        return False, why, None
    return True, f"lavapipe {lvp[0]} (Mesa {mesa if mesa is not None else 'version unknown'})", lvp[0]


def vulkan_status() -> tuple[bool, str]:
    """(usable, reason): whether SAPIEN can render here, and which driver (or what is missing)."""
    return _vulkan_driver()[:2]


def ensure_vulkan() -> str:
    """Point Vulkan at a driver SAPIEN accepts (lavapipe when there is no GPU); raise with the fix if none."""
    ok, reason, lavapipe = _vulkan_driver()
    if not ok:
        raise VulkanUnavailable(reason)
    if lavapipe is not None:
        json.loads(lavapipe.read_text())  # a readable manifest, or fail here rather than inside SAPIEN
        os.environ["VK_ICD_FILENAMES"] = str(lavapipe)
    return reason


def sim_backend(requested: str = "auto") -> str:
    """ManiSkill's simulation backend: the GPU one when CUDA is present, else the CPU one."""
    if requested != "auto":
        return requested
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


@dataclass(frozen=True)
class ManiSkillConfig:
    task: str
    size: int = 128  # the sensor camera's height and width
    horizon: int | None = None  # None: the task's max_episode_steps (50)
    tail: int = 5  # frames recorded after the first success
    negative_length: int = 50  # frames per random rollout
    max_retries: int = 20
    backend: str = "auto"  # auto | cpu | gpu

    @property
    def cameras(self) -> tuple[str, ...]:
        return (CAMERA,)

    def __post_init__(self) -> None:
        check_task(self.task)
        if not 16 <= self.size <= 1024:
            raise ValueError(f"size must be in [16, 1024], got {self.size}")
        for name, value in (("tail", self.tail), ("negative_length", self.negative_length),
                            ("max_retries", self.max_retries)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")


def make_env(task: str, *, obs_mode: str = "state", size: int = 128, backend: str = "auto",
             reward_mode: str = "normalized_dense", render_mode: str | None = None):
    """One ManiSkill env (num_envs=1) with the end-effector controller the experts and PPO use."""
    import gymnasium as gym

    try:
        import mani_skill.envs  # noqa: F401  (registers the tasks)
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(f"ManiSkill is not installed ({e}): pip install -e '.[maniskill]' "
                                  "(or STDR_EXTRAS=dev,maniskill make setup)") from e

    if "rgb" in obs_mode or render_mode is not None:
        ensure_vulkan()
    kwargs = {"sensor_configs": {"width": size, "height": size}} if "rgb" in obs_mode else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(task, num_envs=1, obs_mode=obs_mode, control_mode=CONTROL_MODE, reward_mode=reward_mode,
                        sim_backend=sim_backend(backend), render_mode=render_mode, **kwargs)


def split_observation(obs) -> tuple[np.ndarray, np.ndarray]:
    """(sensor frame HxWx3 uint8, state vector float32) of a single-env "rgb+state" observation."""
    rgb = obs["sensor_data"][CAMERA]["rgb"][0].detach().cpu().numpy().astype(np.uint8)
    return rgb, obs["state"][0].detach().cpu().numpy().astype(np.float32)


class ScriptedExpert:
    """Waypoints on privileged state: move above the approach point, descend, then push / pull the
    cube towards the goal, or grasp it and carry it to the goal."""

    def __init__(self, task: str) -> None:
        self.task = check_task(task)
        self.reset()

    def reset(self) -> None:
        self.phase, self.hold = 0, 0

    @staticmethod
    def _move(p: ManiSkillProbe, target: np.ndarray, grip: float, gain: float = 10.0) -> np.ndarray:
        delta = np.clip((target - p.tcp) * gain, -1.0, 1.0)  # action 1.0 moves the target 10 cm
        return np.concatenate([delta, [grip]]).astype(np.float32)

    def act(self, p: ManiSkillProbe) -> np.ndarray:
        closed, opened, h = -1.0, 1.0, p.half_size
        if self.task in ("PushCube-v1", "PullCube-v1"):
            sign = -1.0 if self.task == "PushCube-v1" else 1.0  # the side of the cube the TCP works from
            side = np.array([sign * (h + 0.03), 0.0, 0.0])
            above = p.obj + side + [0.0, 0.0, 0.05]
            if self.phase == 0:
                if np.linalg.norm(p.tcp - above) < 0.01:
                    self.phase = 1
                return self._move(p, above, closed)
            if self.phase == 1:
                if abs(p.tcp[2] - p.obj[2]) < 0.01:
                    self.phase = 2
                return self._move(p, p.obj + side, closed)
            # drive the contact point a little past the goal centre along x
            end = np.array([p.goal[0] - sign * 0.02 + sign * (h + 0.005), p.obj[1], p.obj[2]])
            return self._move(p, end, closed, gain=6.0)
        # PickCube
        if self.phase == 0:
            above = p.obj + [0.0, 0.0, 0.05]
            if np.linalg.norm(p.tcp - above) < 0.01:
                self.phase = 1
            return self._move(p, above, opened)
        if self.phase == 1:
            if np.linalg.norm(p.tcp - p.obj) < 0.006:
                self.phase = 2
            return self._move(p, p.obj, opened)
        if self.phase == 2:
            self.hold += 1
            if self.hold >= 4:
                self.phase = 3
            return self._move(p, p.obj, closed)
        return self._move(p, p.goal, closed, gain=8.0)


class ManiSkillSource(SimulatorSource):
    """Records episodes of one ManiSkill task: frames of its sensor camera, the flattened state
    observation (`obs["state"]`), actions, the normalized dense reward, success and truth labels."""

    def __init__(self, config: ManiSkillConfig, policy: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.config = config
        self.policy = policy
        self.spec: StageSpec = stage_spec(config.task)
        self.gym_env = make_env(config.task, obs_mode="rgb+state", size=config.size, backend=config.backend)
        self.env = self.gym_env.unwrapped
        max_steps = int(self.gym_env.spec.max_episode_steps or 50)
        self.horizon = config.horizon or max_steps
        self.fps = int(self.env.control_freq)
        self.expert = ScriptedExpert(config.task)
        self._probes = ManiSkillProbeReader(self.env, config.task)
        self._obs = None

    @property
    def state_dim(self) -> int:
        return int(self.gym_env.observation_space["state"].shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self.gym_env.action_space.shape[-1])

    def rollout(self, kind: str, seed: int) -> Episode:
        """One episode of `kind`, as long as `EpisodeLength` says."""
        cfg = self.config
        length = EpisodeLength(kind, horizon=self.horizon, tail=cfg.tail, negative_length=cfg.negative_length,
                               has_policy=self.policy is not None, source="ManiSkillSource")
        obs, _ = self.gym_env.reset(seed=seed)
        self.expert.reset()
        rng = np.random.default_rng(seed)
        low, high = self.gym_env.action_space.low.reshape(-1), self.gym_env.action_space.high.reshape(-1)
        ep = Episode(kind=kind, seed=seed, task=self.spec.instruction, images={CAMERA: []})
        tracker = StageTracker(self.spec)
        probe = self._probes.read(after_reset=True)
        stage = tracker.reset(probe)
        for t in range(length.max_frames):
            rgb, state = split_observation(obs)
            if kind == "expert":
                action = self.expert.act(probe)
            elif kind == "random":
                action = rng.uniform(low, high).astype(np.float32)
            else:
                action = np.asarray(self.policy(state), dtype=np.float32)
            action = np.clip(action, low, high)
            obs, reward, _, _, info = self.gym_env.step(action[None])
            success = bool(info["success"][0])
            ep.add({CAMERA: rgb}, state, action, float(reward[0]), success, stage, probe.grasp)
            probe = self._probes.read()
            stage = tracker.update(probe)
            if length.done(t, success):
                break
        return ep

    def close(self) -> None:
        self.gym_env.close()


class ManiSkillTaskEnv(gym.Env):
    """A ManiSkill task as a Gymnasium env for RL, like `MetaWorldTaskEnv`: numpy state observations
    (`obs["state"]`), ManiSkill's normalized dense reward in [0, 1] (`reward_scale` 1), `info["is_success"]`,
    the truth stage and grasp (with `truth`; evaluation only), a horizon, and episodes that end at the first
    success. `reset(seed=s)` starts a reproducible stream of initial configurations. Given
    `render_size`, the sensor camera is rendered every step and `render_camera` returns its frame."""

    reward_scale = 1.0

    def __init__(self, task: str, horizon: int | None = None, terminate_on_success: bool = True,
                 render_size: int | None = None, backend: str = "auto", truth: bool = False) -> None:
        self.task = check_task(task)
        self.render_size = render_size
        self._env = make_env(task, obs_mode="rgb+state" if render_size else "state", size=render_size or 128,
                             backend=backend)
        self.env = self._env.unwrapped
        limit = int(self._env.spec.max_episode_steps or 50)
        self.horizon = int(horizon or limit)
        if not 1 <= self.horizon <= limit:
            raise ValueError(f"horizon must be in [1, {limit}] for {task}, got {self.horizon}")
        self.terminate_on_success = terminate_on_success
        space = self._env.observation_space["state"] if render_size else self._env.observation_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (int(space.shape[-1]),), np.float32)
        act = self._env.action_space
        self.action_space = gym.spaces.Box(act.low.reshape(-1), act.high.reshape(-1), dtype=np.float32)
        self.stage_spec: StageSpec = stage_spec(task)
        self._probes = ManiSkillProbeReader(self.env, task) if truth else None  # is_grasping: contact queries
        self._tracker = StageTracker(self.stage_spec)
        self._seeds = SeedStream()
        self._frame: np.ndarray | None = None
        self._t = 0

    def _observe(self, obs) -> np.ndarray:
        if not self.render_size:  # obs_mode "state": the flat state tensor
            return obs[0].detach().cpu().numpy().astype(np.float32)
        self._frame, state = split_observation(obs)
        return state

    def render_camera(self, camera: str, size: int) -> np.ndarray:
        if camera != CAMERA or size != self.render_size:
            raise ValueError(f"{self.task}: renders {CAMERA!r} at {self.render_size}px; "
                             f"asked for {camera!r} at {size}px")
        assert self._frame is not None, "reset() first"
        return self._frame

    def reset(self, *, seed: int | None = None, options=None):
        self._t = 0
        obs, _ = self._env.reset(seed=self._seeds.next(seed))
        info = {"is_success": False}
        if self._probes is not None:
            probe = self._probes.read(after_reset=True)
            info |= {"truth_stage": self._tracker.reset(probe), "truth_grasp": probe.grasp}
        return self._observe(obs), info

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(1, -1), self.action_space.low,
                         self.action_space.high)
        obs, reward, _, _, info = self._env.step(action)
        self._t += 1
        success = bool(info["success"][0])
        out = {"is_success": success}
        if self._probes is not None:
            probe = self._probes.read()
            out |= {"truth_stage": self._tracker.update(probe), "truth_grasp": probe.grasp}
        terminated = self.terminate_on_success and success
        return self._observe(obs), float(reward[0]), terminated, self._t >= self.horizon, out

    def close(self) -> None:
        self._env.close()
