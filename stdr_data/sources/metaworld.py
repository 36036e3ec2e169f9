"""MetaWorld v3 scripted experts and random rollouts, recorded with ground-truth stages and grasps.

Initial configurations are randomised and reproducible: each episode slot draws its own seed from
(base seed, kind, slot, retry), the way LeRobot's MetaWorld env seeds object placement
(`_freeze_rand_vec = False`, `seeded_rand_vec = True`, `env.seed(s)`). So an episode never depends
on which episodes ran before it, which is what makes `--resume` exact.
"""

from __future__ import annotations

import difflib
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from stdr_data.render import CameraRenderer, check_cameras, check_profile, check_size
from stdr_data.sources.episode import Episode
from stdr_data.sources.simulator import EpisodeLength, SeedStream, SimulatorSource
from stdr_data.stages import StageSpec, StageTracker
from stdr_data.stages.metaworld import MetaWorldProbeReader, stage_spec

PLATFORM = "metaworld"
ROBOT_TYPE = "sawyer"


def v3_tasks() -> list[str]:
    import metaworld

    return sorted(metaworld.ALL_V3_ENVIRONMENTS)


def check_task(task: str) -> str:
    tasks = v3_tasks()
    if task not in tasks:
        close = difflib.get_close_matches(task, tasks, n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"unknown MetaWorld task {task!r}.{hint} Valid tasks: {', '.join(tasks)}")
    return task


@dataclass(frozen=True)
class MetaWorldConfig:
    task: str
    cameras: tuple[str, ...] = ("corner",)
    size: int = 128
    horizon: int | None = None  # None: the env's max_path_length (500)
    tail: int = 10  # frames recorded after the first success
    negative_length: int = 100  # frames per random rollout
    max_retries: int = 20  # failed expert attempts allowed per slot before giving up
    failure_length: int = 100  # frames per scripted near-miss failure
    render_profile: str = "full"  # full | fast (decimated visual meshes, stdr_data.render)

    def __post_init__(self) -> None:
        check_task(self.task)
        check_size(self.size)
        check_profile(self.render_profile)
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        for name, value in (("tail", self.tail), ("negative_length", self.negative_length),
                            ("max_retries", self.max_retries), ("failure_length", self.failure_length)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")


def seeded_reset(env, seed: int) -> np.ndarray:
    """Reset an (unwrapped, randomising) MetaWorld env to the initial configuration drawn from `seed`."""
    env.seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, _ = env.reset()
    # MetaWorld's reset leaves derived quantities (site/body positions, hence the observation) stale
    # until the next step: recompute them so frame 0's image, state and truth match the reset state.
    mujoco.mj_forward(env.model, env.data)
    obs = env._get_obs()
    obs[18:36] = obs[:18]  # no previous frame at reset (as MetaWorld's reset does)
    return obs.astype(np.float64)


def make_randomising_env(task: str):
    """gym.make's MT1 env for `task` with per-episode random initial configurations enabled."""
    import metaworld  # noqa: F401  (registers Meta-World/* envs)

    check_task(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MetaWorld's obs-space warnings on every reset
        gym_env = gym.make("Meta-World/MT1", env_name=task, seed=0)
        gym_env.reset(seed=0)  # sets an MT1 task (goal observable), then we seed per episode
    env = gym_env.unwrapped
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return gym_env


# Experts that read the goal from the observation's last three entries (metaworld.policies); the
# others go where the object is (obs[4:7]).
GOAL_READING_TASKS = ("pick-place-v3", "stick-push-v3", "peg-insert-side-v3", "coffee-push-v3")


def failure_kinds(task: str) -> tuple[str, ...]:
    """The near misses that make sense on `task`. Grasp tasks: stop-early, miss-grasp, drop,
    wrong-goal; the others: stop-early, wrong-goal. No overshoot on MetaWorld: every path past a
    goal crosses MetaWorld's success region first (and a pressed button or opened drawer pushed
    further still counts as success), so it never makes an unsuccessful episode."""
    spec = stage_spec(task)
    if spec.grasp_stage is not None:
        return ("stop-early", "miss-grasp", "drop", "wrong-goal")
    return ("stop-early", "wrong-goal")


class NearMiss:
    """The scripted expert, perturbed into one kind of near miss (the episodes a learning agent
    produces, where reward hacking lives). Reads the truth stage to know when to act.

    - stop-early: the expert until it has been a few frames in a random stage 1..K-1, then the arm
      holds still (the gripper keeps its last command, so a held object stays held);
    - miss-grasp: the gripper never closes: the arm reaches and comes away empty;
    - drop: the expert until a few frames after the grasp stage, then the gripper opens for good;
    - wrong-goal: the expert is shown a goal (goal-reading tasks: 12-20 cm off) or an object
      position (the others: 6-10 cm off) that is not the real one: it carries / works elsewhere.
    """

    def __init__(self, kind: str, task: str, expert, spec: StageSpec, rng: np.random.Generator) -> None:
        self.kind, self.expert, self.spec = kind, expert, spec
        self.stop_stage = int(rng.integers(1, spec.num_stages)) if spec.num_stages > 1 else 0
        self.delay = int(rng.integers(0, 8))
        self.drop_delay = int(rng.integers(2, 12))
        angle = rng.uniform(0, 2 * np.pi)
        goal_reading = task in GOAL_READING_TASKS
        radius = rng.uniform(0.12, 0.20) if goal_reading else rng.uniform(0.06, 0.10)
        self.offset = np.array([np.cos(angle), np.sin(angle), 0.0]) * radius
        self.slice = slice(-3, None) if goal_reading else slice(4, 7)
        self._since: int | None = None
        self._last_grip = -1.0

    def __call__(self, obs: np.ndarray, stage: int) -> np.ndarray:
        if self.kind == "wrong-goal":
            seen = obs.copy()
            seen[self.slice] = seen[self.slice] + self.offset
            return self.expert.get_action(seen)
        action = np.asarray(self.expert.get_action(obs), dtype=np.float32).copy()
        if self.kind == "miss-grasp":
            action[3] = -1.0
        elif self.kind == "drop":
            g = self.spec.grasp_stage
            if g is not None and stage > g:
                self._since = 0 if self._since is None else self._since + 1
            if self._since is not None and self._since >= self.drop_delay:
                action[3] = -1.0
        elif self.kind == "stop-early":
            if stage >= self.stop_stage:
                self._since = 0 if self._since is None else self._since + 1
            if self._since is not None and self._since >= self.delay:
                action[:3] = 0.0
                action[3] = self._last_grip
        self._last_grip = float(action[3])
        return action


class MetaWorldTaskEnv(gym.Wrapper):
    """A MetaWorld v3 task as a Gymnasium env for RL: random initial configurations drawn from the
    reset seed (the same draw as the converters' episodes), a horizon (truncation), and
    `info["is_success"]`; episodes end (terminated) at the first success unless asked otherwise.
    `reset(seed=s)` starts a reproducible stream of configurations; the unseeded resets that follow
    (SB3's auto-resets) draw their seeds from it. With `truth`, `info["truth_stage"]` /
    `info["truth_grasp"]` are the privileged ground truth the converters record: for evaluation
    only, never the reward (off by default: it reads contacts every step)."""

    reward_scale = 10.0  # MetaWorld v3's shaped reward is in [0, 10] (10 = success)

    def __init__(self, task: str, horizon: int | None = None, terminate_on_success: bool = True,
                 truth: bool = False) -> None:
        self._gym_env = make_randomising_env(task)
        # the raw SawyerXYZEnv: gym.make's TimeLimit / AutoTerminateOnSuccess would count across our resets
        super().__init__(self._gym_env.unwrapped)
        base = self.env
        self.task = task
        self.horizon = int(horizon or base.max_path_length)
        if not 1 <= self.horizon <= base.max_path_length:
            raise ValueError(f"horizon must be in [1, {base.max_path_length}], got {self.horizon}")
        self.terminate_on_success = terminate_on_success
        self.stage_spec: StageSpec = stage_spec(task)
        self._probes = MetaWorldProbeReader(base, task) if truth else None
        self._tracker = StageTracker(self.stage_spec)
        self._seeds = SeedStream()
        self._t = 0

    def reset(self, *, seed: int | None = None, options=None):
        self._t = 0
        obs = seeded_reset(self.env, self._seeds.next(seed))
        info = {"is_success": False}
        if self._probes is not None:
            probe = self._probes.read()
            info |= {"truth_stage": self._tracker.reset(probe), "truth_grasp": probe.grasp}
        return obs.astype(np.float32), info

    def step(self, action):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        self._t += 1
        info["is_success"] = bool(info.get("success", False))
        if self._probes is not None:
            probe = self._probes.read()
            info["truth_stage"], info["truth_grasp"] = self._tracker.update(probe), probe.grasp
        terminated = bool(terminated) or (self.terminate_on_success and info["is_success"])
        truncated = bool(truncated) or self._t >= self.horizon
        return obs.astype(np.float32), float(reward), bool(terminated), truncated, info

    def close(self) -> None:
        self._gym_env.close()


class MetaWorldSource(SimulatorSource):
    """One MetaWorld task: a single env + renderer, reused for every episode. Close it when done."""

    def __init__(self, config: MetaWorldConfig, policy: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        """`policy` (state -> action) is what "policy" episodes run: e.g. a trained PPO agent."""
        from metaworld.policies import ENV_POLICY_MAP

        self.config = config
        self.policy = policy
        self.spec: StageSpec = stage_spec(config.task)
        self._gym_env = make_randomising_env(config.task)
        env = self.env = self._gym_env.unwrapped
        check_cameras(env.model, list(config.cameras), f"MetaWorld {config.task}")
        self.horizon = config.horizon or int(env.max_path_length)
        if not 1 <= self.horizon <= env.max_path_length:
            raise ValueError(f"horizon must be in [1, {env.max_path_length}], got {self.horizon}")
        self.fps = int(round(1.0 / env.dt))
        self.expert = ENV_POLICY_MAP[config.task]()  # the scripted policy (metaworld.policies)
        self._probes = MetaWorldProbeReader(env, config.task)
        self.renderer = CameraRenderer(env.model, list(config.cameras), config.size, config.size,
                                       profile=config.render_profile, xml_path=env.fullpath)

    # -- description --------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return int(self.env.observation_space.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.env.action_space.shape[0])

    # -- episodes -----------------------------------------------------------------------------
    def reset(self, seed: int) -> np.ndarray:
        """Reset to the initial configuration drawn from `seed`; returns the observation."""
        return seeded_reset(self.env, seed)

    def rollout(self, kind: str, seed: int, render: bool = True, failure: str | None = None) -> Episode:
        """Record one episode of `kind`, as long as `EpisodeLength` says (`render=False`: no frames);
        kind "failure" is the scripted near miss `failure` (see `NearMiss`)."""
        cfg = self.config
        length = EpisodeLength(kind, horizon=self.horizon, tail=cfg.tail, negative_length=cfg.negative_length,
                               has_policy=self.policy is not None, source="MetaWorldSource",
                               failure_length=cfg.failure_length)
        obs = self.reset(seed)
        near_miss = None
        if kind == "failure":
            if failure not in failure_kinds(cfg.task):
                raise ValueError(f"failure kind {failure!r} makes no sense for {cfg.task}; its kinds: "
                                 f"{', '.join(failure_kinds(cfg.task))}")
            near_miss = NearMiss(failure, cfg.task, self.expert, self.spec, np.random.default_rng(seed))
            policy = None
        elif kind == "expert":
            policy: Callable[[np.ndarray], np.ndarray] = self.expert.get_action
        elif kind == "random":
            rng = np.random.default_rng(seed)
            low, high = self.env.action_space.low, self.env.action_space.high

            def policy(_obs: np.ndarray) -> np.ndarray:
                return rng.uniform(low, high)
        else:
            policy = self.policy

        ep = Episode(kind=kind, seed=seed, task=self.spec.instruction,
                     images={cam: [] for cam in cfg.cameras})
        tracker = StageTracker(self.spec)
        probe = self._probes.read()
        stage = tracker.reset(probe)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn when their gains saturate the action
            for t in range(length.max_frames):
                images = self.renderer.render(self.env.data) if render else {}
                chosen = near_miss(obs, stage) if near_miss is not None else policy(obs)
                action = np.clip(np.asarray(chosen, dtype=np.float32), -1.0, 1.0)
                next_obs, reward, _, _, info = self.env.step(action)
                ep.add(images, obs, action, float(reward), bool(info["success"]), stage, probe.grasp)
                probe = self._probes.read()
                stage = tracker.update(probe)
                obs = next_obs
                if length.done(t, bool(info["success"])):
                    break
        return ep

    def close(self) -> None:
        self.renderer.close()
        self._gym_env.close()
