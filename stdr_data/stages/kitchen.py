"""Franka Kitchen stage definitions: one stage per sub-task, in the order they are to be completed.

A sub-task counts as complete the way gymnasium-robotics' FrankaKitchen-v1 counts it: the joints of
its object (`OBS_ELEMENT_INDICES`) within `BONUS_THRESH` of their goal (`OBS_ELEMENT_GOALS`), by
Euclidean distance. Stage k means k sub-tasks are done and the (k+1)-th is being worked on; the
episode succeeds when the last one is done. The probe is the simulator's qpos (30 values: 9 robot
joints, 21 object joints).
"""

from __future__ import annotations

import numpy as np

from stdr_data.stages import StageSpec

INSTRUCTIONS = {
    "microwave": "open the microwave", "kettle": "move the kettle to the top left burner",
    "light switch": "turn on the light switch", "slide cabinet": "slide the cabinet door open",
    "hinge cabinet": "open the hinged cabinet door", "bottom burner": "turn the bottom burner knob",
    "top burner": "turn the top burner knob",
}


def _constants():
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    return OBS_ELEMENT_INDICES, OBS_ELEMENT_GOALS, BONUS_THRESH


def sub_tasks() -> tuple[str, ...]:
    return tuple(_constants()[1])


def check_tasks(tasks: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    known = sub_tasks()
    unknown = [t for t in tasks if t not in known]
    if not tasks or unknown or len(set(tasks)) != len(tasks):
        raise ValueError(f"kitchen sub-tasks must be distinct names from {', '.join(known)}; got {list(tasks)}")
    return tuple(tasks)


def task_distance(qpos: np.ndarray, task: str) -> float:
    """Distance of the sub-task's object joints to their goal (what FrankaKitchen-v1 thresholds)."""
    indices, goals, _ = _constants()
    return float(np.linalg.norm(np.asarray(qpos)[indices[task]] - goals[task]))


def task_done(qpos: np.ndarray, task: str) -> bool:
    return task_distance(qpos, task) < _constants()[2]


def completed(qpos: np.ndarray, tasks: tuple[str, ...]) -> int:
    """How many of `tasks` are done, counted in order (a later one done early does not count yet)."""
    n = 0
    for task in tasks:
        if not task_done(qpos, task):
            break
        n += 1
    return n


def _entry(task: str):
    def entry(qpos: np.ndarray, _start: np.ndarray) -> bool:
        return task_done(qpos, task)

    entry.__name__ = f"{task.replace(' ', '_')}_done"
    return entry


def stage_spec(tasks: list[str] | tuple[str, ...]) -> StageSpec[np.ndarray]:
    tasks = check_tasks(tasks)
    name = "kitchen-" + "-".join(t.replace(" ", "_") for t in tasks)
    instruction = ", then ".join(INSTRUCTIONS.get(t, t) for t in tasks)
    return StageSpec(name, instruction, tasks, tuple(_entry(t) for t in tasks[:-1]), None,
                     notes="stage k: k sub-tasks done in order; success: all done")
