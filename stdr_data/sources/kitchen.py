"""Franka Kitchen (gymnasium-robotics FrankaKitchen-v1) -> LeRobot datasets: demos replayed from
Minari datasets, or scripted experts (microwave, light switch, slide cabinet, and sequences of them).

The paper's kitchen demos are D4RL's (in Minari: D4RL/kitchen/complete-v2, partial-v2, mixed-v2).
Minari stores observations, not frames: each recorded state is restored into the simulator and
rendered from a fixed overview camera (gymnasium-robotics' default viewpoint), with the one tuned
MuJoCo renderer. The state is recovered from the 59-d observation (robot qpos 9 | robot qvel 9 |
object qpos 21 | object qvel 20); FrankaKitchen-v1 adds small observation noise (1% of the robot's
noise amplitude, 0.05% of the objects'), far below what shows in a 128x128 image. Truth stages
come from which sub-tasks are complete (stdr_data.stages.kitchen); an episode that completes all of
its sub-tasks is an expert demo, one that does not is stored as a failure.

    stdr-data convert kitchen --minari D4RL/kitchen/complete-v2 --out data/kitchen-complete
    stdr-data convert kitchen --minari path/to/dataset --tasks microwave kettle --out data/kitchen-mk
    stdr-data convert kitchen --tasks microwave --episodes 30 --negatives 5 --out data/kitchen-microwave

Minari downloads datasets where the machine reaches its hub (`minari download D4RL/kitchen/complete-v2`);
here only datasets already in the local Minari store (or a dataset folder) can be read. The scripted
experts (`ScriptedKitchenExpert`) use privileged state: the handle sites and the microwave's hinge.
FrankaKitchen-v1 resets to one fixed state, so each episode starts after a few un-recorded random
arm steps drawn from its seed, and the expert's approach points are jittered by up to 1 cm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from stdr_data.render import CameraRenderer, check_size
from stdr_data.sources.episode import Episode
from stdr_data.sources.simulator import EpisodeLength, SeedStream, SimulatorSource
from stdr_data.stages import StageSpec, StageTracker
from stdr_data.stages.kitchen import check_tasks, completed, stage_spec

PLATFORM = "kitchen"
ROBOT_TYPE = "franka"
CAMERA = "overview"
ENV_ID = "FrankaKitchen-v1"
N_ROBOT, N_OBJECT_QPOS = 9, 21


def overview_camera() -> dict:
    from gymnasium_robotics.envs.franka_kitchen.franka_env import DEFAULT_CAMERA_CONFIG

    return {k: np.asarray(v) if k == "lookat" else float(v) for k, v in DEFAULT_CAMERA_CONFIG.items()}


def state_from_observation(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(qpos 30, qvel 29) of the kitchen model from a FrankaKitchen-v1 observation (59)."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.shape[-1] != 59:
        raise ValueError(f"expected FrankaKitchen-v1's 59-d observation, got shape {obs.shape}")
    r, o = N_ROBOT, N_OBJECT_QPOS
    qpos = np.concatenate([obs[..., :r], obs[..., 2 * r : 2 * r + o]], axis=-1)
    qvel = np.concatenate([obs[..., r : 2 * r], obs[..., 2 * r + o :]], axis=-1)
    return qpos, qvel


def load_minari(dataset: str | Path):
    """A Minari dataset from a folder (holding data/) or an id in the local Minari store."""
    import minari

    path = Path(dataset)
    if path.exists():
        from minari.dataset.minari_dataset import MinariDataset

        return MinariDataset(path / "data" if (path / "data").is_dir() else path)
    try:
        return minari.load_dataset(str(dataset))
    except Exception as e:  # minari raises FileNotFoundError or its own errors for a missing id
        raise FileNotFoundError(f"Minari dataset {dataset!r} is not in the local Minari store ({e}); download it "
                                f"where the hub is reachable (`minari download {dataset}`) or pass its folder") from e


def dataset_tasks(ds) -> tuple[str, ...] | None:
    """The sub-tasks the dataset's env was made with (`tasks_to_complete`), when Minari recorded them."""
    spec = getattr(ds, "spec", None)
    env_spec = getattr(spec, "env_spec", None)
    kwargs = getattr(env_spec, "kwargs", None) or {}
    tasks = kwargs.get("tasks_to_complete")
    return tuple(tasks) if tasks else None


@dataclass(frozen=True)
class KitchenMinariConfig:
    dataset: str  # Minari id or folder
    tasks: tuple[str, ...] | None = None  # default: the dataset's tasks_to_complete
    size: int = 128
    max_episodes: int | None = None

    @property
    def task(self) -> str:
        return "kitchen-" + Path(str(self.dataset)).name

    @property
    def cameras(self) -> tuple[str, ...]:
        return (CAMERA,)

    def __post_init__(self) -> None:
        check_size(self.size)
        if self.tasks is not None:
            check_tasks(self.tasks)


class _KitchenSource(SimulatorSource):
    """What both kitchen sources share: FrankaKitchen-v1 made for `tasks`, the overview camera's
    renderer, 12 fps (the env's 12.5 Hz control), the 59-d state and 9-d action."""

    def _open(self, tasks, size: int, **make_kwargs) -> None:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.tasks = check_tasks(tasks)
        self.spec: StageSpec = stage_spec(self.tasks)
        self.gym_env = gym.make(ENV_ID, tasks_to_complete=list(self.tasks), **make_kwargs)
        self.env = self.gym_env.unwrapped
        self.fps = int(round(1.0 / self.env.robot_env.dt))
        self.renderer = CameraRenderer(self.env.model, [CAMERA], size, size, free_cameras={CAMERA: overview_camera()})

    @property
    def state_dim(self) -> int:
        return 59

    @property
    def action_dim(self) -> int:
        return int(self.gym_env.action_space.shape[0])

    def close(self) -> None:
        self.renderer.close()
        self.gym_env.close()


class KitchenMinariSource(_KitchenSource):
    """Replays a Minari kitchen dataset's episodes in the simulator, one `expert_episode(slot)` each."""

    def __init__(self, config: KitchenMinariConfig) -> None:
        self.config = config
        self.dataset = load_minari(config.dataset)
        tasks = config.tasks or dataset_tasks(self.dataset)
        if not tasks:
            raise ValueError(f"{config.dataset}: the dataset does not record its tasks_to_complete; pass --tasks")
        self._open(tasks, config.size)
        self.episode_ids = sorted(int(i) for i in self.dataset.episode_indices)
        if config.max_episodes is not None:
            self.episode_ids = self.episode_ids[: config.max_episodes]
        if not self.episode_ids:
            raise ValueError(f"{config.dataset}: no episodes")
        self.num_episodes = len(self.episode_ids)

    def _render(self, obs: np.ndarray) -> np.ndarray:
        import mujoco

        data = self.env.data
        data.qpos[:], data.qvel[:] = state_from_observation(obs)
        mujoco.mj_forward(self.env.model, data)
        return self.renderer.render(data)[CAMERA]

    def expert_episode(self, base_seed: int, slot: int) -> Episode:
        """The slot-th episode of the dataset (`seed` = its Minari episode id)."""
        ep_id = self.episode_ids[slot]
        data = next(iter(self.dataset.iterate_episodes([ep_id])))
        obs = data.observations["observation"] if isinstance(data.observations, dict) else data.observations
        obs, actions, rewards = np.asarray(obs), np.asarray(data.actions), np.asarray(data.rewards)
        n = len(actions)
        if len(obs) != n + 1:
            raise ValueError(f"{self.config.dataset} episode {ep_id}: {len(obs)} observations for {n} actions "
                             "(expected one more observation than actions)")
        qpos, _ = state_from_observation(obs)
        done = np.array([completed(q, self.tasks) for q in qpos])
        success = done[1:] == len(self.tasks)
        ep = Episode(kind="expert" if success.any() else "failure", seed=ep_id, task=self.spec.instruction,
                     images={CAMERA: []})
        tracker = StageTracker(self.spec)
        stage = tracker.reset(qpos[0])
        for t in range(n):  # no grasp labels for the kitchen
            ep.add({CAMERA: self._render(obs[t])}, obs[t], actions[t].astype(np.float32), float(rewards[t]),
                   bool(success[t]), stage, False)
            stage = tracker.update(qpos[t + 1])
        return ep

    def random_episode(self, base_seed: int, slot: int) -> Episode:
        raise ValueError("a Minari kitchen conversion has no random rollouts (--negatives 0)")

    policy_episode = random_episode


# The site each sub-task's object is handled at (the end effector's target for the reach term).
TASK_SITES = {"microwave": "microhandle_site", "kettle": "kettle_site", "light switch": "light_site",
              "slide cabinet": "slide_site", "hinge cabinet": "hinge_site2", "bottom burner": "knob2_site",
              "top burner": "knob4_site"}
SCRIPTED_TASKS = ("microwave", "light switch", "slide cabinet")
MICROWAVE_HINGE_XY = np.array([-1.128, 0.455])  # the door's hinge axis (vertical), from the kitchen model
OPEN, CLOSE = 1.0, -1.0  # finger velocity actions


def check_scripted_tasks(tasks) -> tuple[str, ...]:
    unsupported = [t for t in tasks if t not in SCRIPTED_TASKS]
    if unsupported:
        raise ValueError(f"no scripted kitchen expert for {unsupported}; scripted sub-tasks: "
                         f"{', '.join(SCRIPTED_TASKS)} (other sub-tasks come from Minari datasets: --minari)")
    return tuple(tasks)


def _element_indices() -> dict:
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    return OBS_ELEMENT_INDICES


class KitchenController:
    """Cartesian position control of the end effector through FrankaKitchen's joint-velocity actions.

    The env turns a velocity action into a position target `q + v dt` for stiff position servos, so
    a plain differential-IK command sags under gravity (3-4 cm at the cabinets' height). The servos'
    gravity load `qfrc_bias / kp` is added as a feed-forward velocity, which removes the sag."""

    def __init__(self, env) -> None:
        import mujoco

        self.model, self.data = env.model, env.data
        self.dt = float(env.robot_env.dt)
        self.ee = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self.kp = np.array([self.model.actuator_gainprm[i, 0] for i in range(7)])
        self._jac = np.zeros((3, self.model.nv))

    @property
    def position(self) -> np.ndarray:
        return self.data.site_xpos[self.ee].copy()

    def action(self, target: np.ndarray, grip: float, gain: float = 3.0, speed: float = 0.6) -> np.ndarray:
        import mujoco

        mujoco.mj_jacSite(self.model, self.data, self._jac, None, self.ee)
        jac = self._jac[:, :7]
        v = gain * (np.asarray(target) - self.data.site_xpos[self.ee])
        norm = float(np.linalg.norm(v))
        if norm > speed:
            v *= speed / norm
        qd = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(3), v)
        qd += self.data.qfrc_bias[:7] / self.kp / self.dt
        return np.concatenate([np.clip(qd / 2.0, -1.0, 1.0), [grip, grip]])  # actions are velocities / 2


class ScriptedKitchenExpert:
    """Waypoints on privileged state for the microwave (grasp the handle, pull it round the hinge),
    the light switch (the lever between the open fingers, swept sideways) and the slide cabinet (push
    the handle along its rail); sub-tasks in sequence, backing off 12 cm between them. `jitter`
    shifts the approach points (m) so that demos differ."""

    BACK_OFF = np.array([0.0, -0.12, 0.0])
    FINISHED = 0.1  # distance to the sub-task's goal (FrankaKitchen counts it done below 0.3)

    def __init__(self, tasks: tuple[str, ...], sites: dict[str, int], data, jitter: np.ndarray) -> None:
        check_scripted_tasks(tasks)
        self.tasks, self.sites, self.data, self.jitter = tasks, sites, data, jitter
        self.task_index, self.plan, self.step, self.dwell = -1, [], 0, 0

    def _site(self, task: str) -> np.ndarray:
        return self.data.site_xpos[self.sites[task]].copy()

    def _plan(self, task: str, ee: np.ndarray) -> list[tuple]:
        """(target() -> xyz, grip, tolerance, dwell steps) waypoints; the last one is followed to the end."""
        s, j = self._site(task), self.jitter
        back = [(lambda p=ee + self.BACK_OFF: p, OPEN, 0.03, 2)] if self.task_index > 0 else []
        if task == "microwave":
            r0 = s[:2] - MICROWAVE_HINGE_XY
            door = int(_element_indices()["microwave"][0])

            def around_hinge(lead: float = 0.3) -> np.ndarray:
                q = float(self.data.qpos[door]) - lead  # the door angle, opening towards negative
                c, n = np.cos(q), np.sin(q)
                return np.array([*(MICROWAVE_HINGE_XY + [c * r0[0] - n * r0[1], n * r0[0] + c * r0[1]]), s[2]])

            return back + [(lambda: s + self.BACK_OFF + j, OPEN, 0.02, 0), (lambda: s, OPEN, 0.02, 0),
                           (lambda: s, CLOSE, 0.02, 6), (around_hinge, CLOSE, 0.0, 0)]
        if task == "light switch":
            return back + [(lambda: s + self.BACK_OFF + j, OPEN, 0.02, 0), (lambda: s, OPEN, 0.02, 0),
                           (lambda: s + [-0.30, 0.0, 0.0], OPEN, 0.0, 0)]
        # slide cabinet: from the handle's left, along +x
        return back + [(lambda: s + [-0.10, -0.12, 0.0] + j, OPEN, 0.02, 0),
                       (lambda: s + [-0.06, 0.0, 0.0], OPEN, 0.02, 0), (lambda: s + [0.40, 0.0, 0.0], OPEN, 0.0, 0)]

    def act(self, controller: KitchenController) -> np.ndarray:
        from stdr_data.stages.kitchen import task_distance

        k = self.task_index
        # A sub-task is left only once well past FrankaKitchen's completion threshold, so that the
        # object springing back when released (the microwave door does) does not undo it.
        if k < 0 or (k < len(self.tasks) - 1 and task_distance(self.data.qpos, self.tasks[k]) < self.FINISHED):
            self.task_index = k = k + 1
            self.plan, self.step, self.dwell = self._plan(self.tasks[k], controller.position), 0, 0
        target_fn, grip, tol, dwell = self.plan[self.step]
        target = target_fn()
        if self.step < len(self.plan) - 1 and np.linalg.norm(controller.position - target) < tol:
            self.dwell += 1
            if self.dwell > dwell:
                self.step, self.dwell = self.step + 1, 0
        return controller.action(target, grip)


@dataclass(frozen=True)
class KitchenScriptedConfig:
    tasks: tuple[str, ...]
    size: int = 128
    horizon: int = 280  # FrankaKitchen-v1's episode limit
    tail: int = 5  # frames recorded after the last sub-task is done
    negative_length: int = 60
    max_retries: int = 20
    warmup: int = 4  # un-recorded random arm steps before each episode: demos start from different poses
    jitter: float = 0.01  # approach points shifted up to this much (m) per episode

    @property
    def task(self) -> str:
        return "kitchen-" + "-".join(t.replace(" ", "_") for t in self.tasks)

    @property
    def cameras(self) -> tuple[str, ...]:
        return (CAMERA,)

    def __post_init__(self) -> None:
        check_size(self.size)
        check_tasks(self.tasks)
        for name in ("horizon", "negative_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tail", "max_retries", "warmup"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class KitchenScriptedSource(_KitchenSource):
    """Scripted kitchen experts, random rollouts and policy rollouts on FrankaKitchen-v1, recorded
    like the Minari replays: overview camera, the 59-d observation, the env's reward, success when
    every sub-task is done, truth stages."""

    def __init__(self, config: KitchenScriptedConfig, policy=None) -> None:
        import mujoco

        if policy is None:  # fail now, not at the first expert episode
            check_scripted_tasks(config.tasks)
        self.config, self.policy = config, policy
        self._open(config.tasks, config.size, terminate_on_tasks_completed=False,
                   max_episode_steps=config.horizon + config.warmup, disable_env_checker=True)
        self.controller = KitchenController(self.env)
        self.sites = {t: mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_SITE, TASK_SITES[t]) for t in self.tasks}

    def rollout(self, kind: str, seed: int) -> Episode:
        """One episode of `kind`, as long as `EpisodeLength` says, after `warmup` un-recorded arm steps."""
        cfg = self.config
        length = EpisodeLength(kind, horizon=cfg.horizon, tail=cfg.tail, negative_length=cfg.negative_length,
                               has_policy=self.policy is not None, source="KitchenScriptedSource")
        rng = np.random.default_rng(seed)
        obs, _ = self.gym_env.reset(seed=seed)
        for _ in range(cfg.warmup):
            a = np.zeros(9)
            a[:7] = rng.uniform(-0.3, 0.3, 7)
            obs, *_ = self.gym_env.step(a)
        if kind == "expert":
            expert = ScriptedKitchenExpert(self.tasks, self.sites, self.env.data,
                                           rng.uniform(-cfg.jitter, cfg.jitter, 3))
        ep = Episode(kind=kind, seed=seed, task=self.spec.instruction, images={CAMERA: []})
        tracker = StageTracker(self.spec)
        stage = tracker.reset(self.env.data.qpos.copy())
        for t in range(length.max_frames):
            state = obs["observation"].astype(np.float32)  # a copy: the env updates its observation in place
            if kind == "expert":
                action = expert.act(self.controller)
            elif kind == "random":
                action = rng.uniform(-1.0, 1.0, self.action_dim)
            else:
                action = self.policy(state)
            action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
            image = self.renderer.render(self.env.data)[CAMERA]
            obs, reward, _, _, _ = self.gym_env.step(action)
            qpos = self.env.data.qpos.copy()
            success = completed(qpos, self.tasks) == len(self.tasks)
            # no grasp stage in the kitchen's sub-tasks
            ep.add({CAMERA: image}, state, action.astype(np.float32), float(reward), success, stage, False)
            stage = tracker.update(qpos)
            if length.done(t, success):
                break
        return ep


def kitchen_dense_reward(ee: np.ndarray, sites: dict[str, np.ndarray], qpos: np.ndarray,
                         tasks: tuple[str, ...]) -> float:
    """Human-Dense for Franka Kitchen (the paper wrote its own; D4RL's reward is sparse), in [0, 1]:
    (k + 0.5 * reach + 0.5 * move) / K with k the sub-tasks done in order, reach = 1 - tanh(5 * |ee -
    the current sub-task's handle site|) and move = 1 - tanh(5 * distance of its object joints to
    their goal). Each term rises monotonically as the arm approaches and moves the object, and a
    finished sub-task is worth more than any progress on the next."""
    from stdr_data.stages.kitchen import completed, task_distance

    k = completed(qpos, tasks)
    if k == len(tasks):
        return 1.0
    task = tasks[k]
    reach = 1.0 - np.tanh(5.0 * float(np.linalg.norm(ee - sites[task])))
    move = 1.0 - np.tanh(5.0 * task_distance(qpos, task))
    return float((k + 0.5 * reach + 0.5 * move) / len(tasks))


class KitchenTaskEnv(gym.Env):
    """FrankaKitchen-v1 for RL, like MetaWorldTaskEnv: the 59-d state observation, the dense reward
    above (`reward_scale` 1), `info["is_success"]` when every sub-task is done, the truth stage
    (with `truth`; evaluation only), a horizon, and episodes that end at success. MuJoCo renders on demand through
    the one tuned renderer; `render_camera` gives the overview camera the converter records."""

    reward_scale = 1.0

    def __init__(self, tasks: tuple[str, ...] | list[str], horizon: int | None = None,
                 terminate_on_success: bool = True, truth: bool = False) -> None:
        import gymnasium_robotics
        import mujoco

        gym.register_envs(gymnasium_robotics)
        self.tasks = check_tasks(tuple(tasks))
        self._env = gym.make(ENV_ID, tasks_to_complete=list(self.tasks), terminate_on_tasks_completed=False)
        self.env = self._env.unwrapped
        limit = int(self._env.spec.max_episode_steps or 280)
        self.horizon = int(horizon or limit)
        if not 1 <= self.horizon <= limit:
            raise ValueError(f"horizon must be in [1, {limit}], got {self.horizon}")
        self.terminate_on_success = terminate_on_success
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (59,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self._env.action_space.shape[0],), np.float32)
        self.stage_spec: StageSpec = stage_spec(self.tasks)
        self._tracker = StageTracker(self.stage_spec) if truth else None
        model = self.env.model
        self._ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._sites = {t: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TASK_SITES[t]) for t in self.tasks}
        self._renderer: CameraRenderer | None = None
        self._seeds = SeedStream()
        self._t = 0

    def dense_reward(self) -> float:
        d = self.env.data
        return kitchen_dense_reward(d.site_xpos[self._ee], {t: d.site_xpos[i] for t, i in self._sites.items()},
                                    d.qpos, self.tasks)

    def render_camera(self, camera: str, size: int) -> np.ndarray:
        if camera != CAMERA:
            raise ValueError(f"the kitchen renders the {CAMERA!r} camera, not {camera!r}")
        if self._renderer is None or self._renderer.height != size:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = CameraRenderer(self.env.model, [CAMERA], size, size,
                                            free_cameras={CAMERA: overview_camera()})
        return self._renderer.render(self.env.data)[CAMERA]

    def reset(self, *, seed: int | None = None, options=None):
        self._t = 0
        obs, _ = self._env.reset(seed=self._seeds.next(seed))
        info = {"is_success": False}
        if self._tracker is not None:
            info |= {"truth_stage": self._tracker.reset(self.env.data.qpos.copy()), "truth_grasp": False}
        return obs["observation"].astype(np.float32), info

    def step(self, action):
        obs, _, _, _, _ = self._env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._t += 1
        qpos = self.env.data.qpos
        success = completed(qpos, self.tasks) == len(self.tasks)
        info = {"is_success": success}
        if self._tracker is not None:
            info |= {"truth_stage": self._tracker.update(qpos.copy()), "truth_grasp": False}
        terminated = self.terminate_on_success and success
        return obs["observation"].astype(np.float32), self.dense_reward(), terminated, self._t >= self.horizon, info

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
