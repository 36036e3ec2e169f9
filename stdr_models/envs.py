"""RL environments with the reward under study, for the PPO recipes.

One place decides, per reward type, what an env must produce: STDR variants render the camera the
reward model was trained on (and only they render anything); `sparse` and `dense` use the env's own
signals. All rewards share one scale, [0, 1] with 1.0 on success; episodes end at success or at the
horizon, and a success is paid as an absorbing state (`AbsorbingSuccess`) unless asked otherwise.

    venv, stdr = make_vec_env(EnvSpec("metaworld", "drawer-open-v3"), "stdr", n_envs=4, seed=0,
                              checkpoint="checkpoints/drawer-open", gamma=0.99)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

from stdr_models.goal_reward import GoalReward
from stdr_models.online import STDRReward
from stdr_models.wrappers import (
    AbsorbingSuccess,
    CameraFeatureWrapper,
    CameraFrameWrapper,
    STDRVecEnvReward,
    StepTimer,
    TaskReward,
    VecWaitTimer,
)

# reward name -> config overrides applied to the STDR checkpoint at load time
STDR_VARIANTS: dict[str, dict] = {
    "stdr": {},
    "stdr-stage-only": {"use_progress": False},  # k/K only: no within-stage progress
    "stdr-no-grasp": {"use_grasp_gate": False},  # the grasp gate never holds the stage back
    "stdr-progress-only": {},  # needs a checkpoint trained without the discriminator (checked below)
}
ENV_REWARDS = ("sparse", "dense")
GOAL_REWARDS = ("vip", "liv")  # baselines (stdr_models.goal_reward), checkpoints from recipes.train_goal_reward
REWARDS = (*STDR_VARIANTS, *ENV_REWARDS, *GOAL_REWARDS)
PLATFORMS = ("metaworld", "maniskill", "kitchen")  # kitchen tasks: sub-tasks joined by commas


def check_reward(reward: str) -> str:
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
    return reward


def needs_images(reward: str) -> bool:
    return check_reward(reward) not in ENV_REWARDS


@dataclass(frozen=True)
class EnvSpec:
    env: str  # platform
    task: str
    horizon: int | None = None  # None: the platform's default episode length

    def __post_init__(self) -> None:
        if self.env not in PLATFORMS:
            raise ValueError(f"unknown env platform {self.env!r}; available: {', '.join(PLATFORMS)}")

    def make(self, terminate_on_success: bool = True, render_size: int | None = None, truth: bool = False):
        """The bare task env (state observations, `info["is_success"]`, truncation at the horizon).
        `render_size`: ManiSkill renders its sensor camera at that size (MetaWorld renders on demand).
        `truth`: also report the privileged truth stage / grasp (evaluation; off in training envs,
        where reading contacts every step would only cost time)."""
        if self.env == "maniskill":
            from stdr_data.sources.maniskill import ManiSkillTaskEnv

            return ManiSkillTaskEnv(self.task, horizon=self.horizon, terminate_on_success=terminate_on_success,
                                    render_size=render_size, truth=truth)
        if self.env == "kitchen":
            from stdr_data.sources.kitchen import KitchenTaskEnv

            return KitchenTaskEnv(self.task.split(","), horizon=self.horizon, terminate_on_success=terminate_on_success,
                                  truth=truth)
        from stdr_data.sources.metaworld import MetaWorldTaskEnv

        return MetaWorldTaskEnv(self.task, horizon=self.horizon, terminate_on_success=terminate_on_success,
                                truth=truth)


def load_stdr_reward(reward: str, checkpoint: str | Path, *, device: str = "auto", num_envs: int = 1,
                     **form) -> STDRReward:
    """The STDR checkpoint as the online reward, with the ablation `reward` asks for; `form`: STDRReward's
    reward-form and hysteresis arguments (form, gamma, cap, hysteresis)."""
    from stdr_models.configuration_stdr import STDRConfig  # noqa: F401  (registers "stdr")
    from stdr_models.modeling_stdr import STDRRewardModel, load_config
    from stdr_models.online import resolve_device

    if reward not in STDR_VARIANTS:
        raise ValueError(f"{reward!r} is not an STDR reward")
    config = load_config(checkpoint)  # "PATH is not an STDR checkpoint: ..." for anything else
    if reward == "stdr-progress-only" and config.use_stage:
        raise ValueError(f"{checkpoint}: --reward stdr-progress-only needs a reward model trained without the stage "
                         "discriminator (`python -m recipes.train_reward ... --no-use-stage`); this one has one")
    if reward != "stdr-progress-only" and not config.use_stage:
        raise ValueError(f"{checkpoint} was trained without the stage discriminator: use --reward stdr-progress-only")
    for key, value in STDR_VARIANTS[reward].items():
        setattr(config, key, value)
    config.device = resolve_device(device)
    model = STDRRewardModel.from_pretrained(checkpoint, config=config)
    return STDRReward(model.to(config.device), num_envs, **form)


def load_goal_reward(reward: str, checkpoint: str | Path, *, device: str = "auto", num_envs: int = 1,
                     **form) -> GoalReward:
    """A VIP/LIV checkpoint as the online reward; its method must be the one asked for."""
    goal = GoalReward.from_pretrained(checkpoint, device=device, num_envs=num_envs, **form)
    if goal.config.method != reward:
        raise ValueError(f"{checkpoint} is a {goal.config.method} reward, not {reward}")
    return goal


def _env_fn(spec: EnvSpec, reward: str, camera: str | None, size: int | None, encoder: dict | None,
            profile: str = "full", timings: bool = False):
    def thunk():
        import stdr_data  # noqa: F401  (headless GL set-up before MuJoCo loads in a fresh worker)

        env = spec.make(render_size=size if camera is not None else None)
        if reward in ENV_REWARDS:
            env = TaskReward(env, reward)
        if camera is not None:
            env = (CameraFeatureWrapper(env, camera, size, profile=profile, **encoder) if encoder
                   else CameraFrameWrapper(env, camera, size, profile))
        return StepTimer(env) if timings else env

    return thunk


def check_render_profile(reward_profile: str, env_profile: str | None, checkpoint) -> str:
    """The profile the env renders with: the reward checkpoint's; asking for another is an error."""
    from stdr_data.render import check_profile

    check_profile(reward_profile)
    if env_profile is not None and check_profile(env_profile) != reward_profile:
        raise ValueError(f"render profile mismatch: the reward checkpoint {checkpoint} was trained on render profile "
                         f"{reward_profile!r}, the env was asked to render {env_profile!r}; render with the "
                         "checkpoint's profile or train a reward model on a dataset converted with "
                         f"--render-profile {env_profile}")
    return reward_profile


def make_vec_env(spec: EnvSpec, reward: str, *, n_envs: int, seed: int, checkpoint: str | Path | None = None,
                 device: str = "auto", gamma: float = 0.99, success_reward: str = "absorbing",
                 render_size: int | None = None, vec: str = "subproc",
                 encode_in_workers: bool = True, render_profile: str | None = None, encoder_runtime: str = "auto",
                 timings: bool = False, reward_form: str | None = None, reward_cap: float | None = None,
                 stage_hysteresis: int = 1) -> tuple[VecEnv, STDRReward | GoalReward | None]:
    """Training envs: task env -> (camera) -> vectorised -> reward -> absorbing success -> VecMonitor.

    With SubprocVecEnv and `encode_in_workers`, each worker renders and encodes its own frames (the
    encoder runs in parallel across workers; the main process runs only the small heads); without,
    the workers send frames and the main process encodes all envs' frames in one call. The env
    renders with the checkpoint's render profile (`render_profile`, when given, must be the same).
    `encoder_runtime`: see stdr_models.encoders.frame_encoder. `timings`: each env worker keeps
    its step / render / encode seconds (wrappers.StepTimer, for recipes.bench_rl). Returns the VecEnv
    and the learned reward it scores with (STDR or VIP/LIV; None for env rewards).
    `reward_form` / `reward_cap` / `stage_hysteresis` (stdr_models.reward_forms) shape the learned
    rewards; None: the default form. The env rewards (sparse, dense) take none of them."""
    from stdr_models.reward_forms import DEFAULT_REWARD_CAP, DEFAULT_REWARD_FORM, check_reward_form

    check_reward(reward)
    if reward in ENV_REWARDS:
        if reward_form is not None or reward_cap is not None or stage_hysteresis != 1:
            raise ValueError(f"--reward {reward} is the env's own reward: --reward-form, --reward-cap and "
                             "--stage-hysteresis apply to learned rewards (stdr*, vip, liv) only")
    else:
        reward_form = reward_form or DEFAULT_REWARD_FORM
        reward_cap = DEFAULT_REWARD_CAP if reward_cap is None else reward_cap
        check_reward_form(reward_form, reward_cap, stage_hysteresis)
        if reward in GOAL_REWARDS and stage_hysteresis != 1:
            raise ValueError(f"--stage-hysteresis applies to STDR rewards (stages); {reward} has none")
    if success_reward not in ("absorbing", "once"):
        raise ValueError(f"success_reward must be 'absorbing' or 'once', got {success_reward!r}")
    if vec not in ("subproc", "dummy"):
        raise ValueError(f"vec must be 'subproc' or 'dummy', got {vec!r}")
    stdr = None
    camera = size = encoder = None
    profile = "full"
    subproc = vec == "subproc" and n_envs > 1
    if needs_images(reward):
        if checkpoint is None:
            raise ValueError(f"--reward {reward} needs --reward-checkpoint (a {reward} checkpoint folder)")
        if reward in GOAL_REWARDS:
            stdr = load_goal_reward(reward, checkpoint, device=device, num_envs=n_envs, form=reward_form,
                                    gamma=gamma, cap=reward_cap)
        else:
            stdr = load_stdr_reward(reward, checkpoint, device=device, num_envs=n_envs, encoder_runtime=encoder_runtime,
                                    form=reward_form, gamma=gamma, cap=reward_cap, hysteresis=stage_hysteresis)
        camera, size = stdr.config.camera, render_size or stdr.image_size
        profile = check_render_profile(getattr(stdr.config, "render_profile", "full"), render_profile, checkpoint)
        if reward in STDR_VARIANTS and subproc and encode_in_workers and stdr.device.type == "cpu":
            encoder = {"encoder": stdr.config.encoder, "pretrained": stdr.config.encoder_pretrained,
                       "image_size": stdr.image_size, "runtime": stdr.encoder_runtime}
            if stdr.encoder_runtime == "onnx":  # export once here, not in every worker at once
                from stdr_models.encoders import export_onnx

                export_onnx(stdr.config.encoder, stdr.image_size)
    elif render_profile is not None:
        raise ValueError(f"--reward {reward} renders nothing, so a render profile does not apply")
    fns = [_env_fn(spec, reward, camera, size, encoder, profile, timings) for _ in range(n_envs)]
    venv: VecEnv = SubprocVecEnv(fns, start_method="spawn") if subproc else DummyVecEnv(fns)
    venv.seed(seed)
    if timings:
        venv = VecWaitTimer(venv)
    if stdr is not None:
        venv = STDRVecEnvReward(venv, stdr)
    if success_reward == "absorbing":
        venv = AbsorbingSuccess(venv, gamma)
    return VecMonitor(venv, info_keywords=("is_success",)), stdr
