"""ManiSkill 3 stage definitions and the probe that reads their privileged state.

Stages follow the tasks' own dense rewards (mani_skill/envs/tasks/tabletop): Push/PullCube reward
reaching the point beside the cube it is pushed or pulled from, then the cube's distance to the goal
region; PickCube rewards reaching, grasping (`agent.is_grasping`), then the cube's distance to the
goal. Entry conditions use the same poses, so truth stages and the Human-Dense reward agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stdr_data.stages import StageSpec

REACH_TOLERANCE = 0.02  # m: the TCP is "at" the push / pull point
MOVED = 0.01  # m: the cube has been moved


@dataclass(frozen=True)
class ManiSkillProbe:
    tcp: np.ndarray  # (3,) tool-centre point
    obj: np.ndarray  # (3,) cube centre
    goal: np.ndarray  # (3,) goal region / site centre
    half_size: float  # cube half size
    grasp: bool  # agent.is_grasping(cube)


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


def _moved(p: ManiSkillProbe, s: ManiSkillProbe) -> bool:
    return _dist(p.obj, s.obj) > MOVED


def _at_push_point(p: ManiSkillProbe, s: ManiSkillProbe) -> bool:
    """PushCube's reward target: just behind the cube (-x), where the push starts."""
    return _dist(p.tcp, p.obj + np.array([-p.half_size - 0.005, 0.0, 0.0])) < REACH_TOLERANCE or _moved(p, s)


def _at_pull_point(p: ManiSkillProbe, s: ManiSkillProbe) -> bool:
    """PullCube's reward target: just in front of the cube (+x), where the pull starts."""
    return _dist(p.tcp, p.obj + np.array([p.half_size + 0.01, 0.0, 0.0])) < REACH_TOLERANCE or _moved(p, s)


def _grasped(p: ManiSkillProbe, s: ManiSkillProbe) -> bool:
    return p.grasp


def _grasped_and_moved(p: ManiSkillProbe, s: ManiSkillProbe) -> bool:
    return p.grasp and _moved(p, s)


# task -> (stage names, entry conditions, grasp stage, cube attribute, goal attribute, instruction)
_DEFINITIONS = {
    "PushCube-v1": (("reach", "push"), (_at_push_point,), None, "obj", "goal_region",
                    "push the cube into the goal region"),
    "PullCube-v1": (("reach", "pull"), (_at_pull_point,), None, "obj", "goal_region",
                    "pull the cube into the goal region"),
    "PickCube-v1": (("reach", "grasp", "move"), (_grasped, _grasped_and_moved), 1, "cube", "goal_site",
                    "pick up the cube and move it to the goal position"),
}
TASKS: tuple[str, ...] = tuple(_DEFINITIONS)


def check_task(task: str) -> str:
    if task not in _DEFINITIONS:
        raise ValueError(f"unknown ManiSkill task {task!r}: stdr has experts and stages for {', '.join(TASKS)}")
    return task


def stage_spec(task: str) -> StageSpec[ManiSkillProbe]:
    names, entries, grasp_stage, _, _, instruction = _DEFINITIONS[check_task(task)]
    return StageSpec(task, instruction, names, entries, grasp_stage)


class ManiSkillProbeReader:
    """Reads `ManiSkillProbe`s from a single-env ManiSkill task (num_envs=1)."""

    def __init__(self, env, task: str) -> None:
        _, _, _, cube, goal, _ = _DEFINITIONS[check_task(task)]
        self.env = env
        self.cube = getattr(env, cube)
        self.goal = getattr(env, goal)
        self.half_size = float(np.asarray(env.cube_half_size).reshape(-1)[0])

    @staticmethod
    def _p(actor) -> np.ndarray:
        return actor.pose.p[0].detach().cpu().numpy().astype(np.float64)

    def read(self, after_reset: bool = False) -> ManiSkillProbe:
        """`after_reset`: the contact forces still hold the previous episode's last step until the
        scene steps again, so the grasp reads False (episodes start with the gripper away from the cube)."""
        env = self.env
        grasp = False if after_reset else bool(env.agent.is_grasping(self.cube)[0])
        return ManiSkillProbe(tcp=self._p(env.agent.tcp), obj=self._p(self.cube), goal=self._p(self.goal),
                              half_size=self.half_size, grasp=grasp)
