"""Franka Kitchen stage definitions: one stage per sub-task, in the order they are to be completed.

A sub-task counts as complete the way gymnasium-robotics' FrankaKitchen-v1 counts it: the joints of
its object (`OBS_ELEMENT_INDICES`) within `BONUS_THRESH` of their goal (`OBS_ELEMENT_GOALS`), by
Euclidean distance. Each sub-task has two stages, like MetaWorld's one-object tasks: "reach <task>"
until its object first moves (`MOVED` from where it started, in its joints' units: rad or m), then
"<task>" until it is done, which starts the next sub-task's reach. Stage 2k therefore means k
sub-tasks are done; the episode succeeds when the last one is. The probe is the simulator's qpos (30
values: 9 robot joints, 21 object joints).
"""

from __future__ import annotations

import numpy as np

from stdr_data.stages import StageSpec

MOVED = 0.02  # a sub-task's object responds once its joints are this far from their start (rad or m)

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


def _done(task: str):
    def entry(qpos: np.ndarray, _start: np.ndarray) -> bool:
        return task_done(qpos, task)

    entry.__name__ = f"{task.replace(' ', '_')}_done"
    return entry


def _moved(task: str):
    indices = _constants()[0][task]

    def entry(qpos: np.ndarray, start: np.ndarray) -> bool:
        return task_done(qpos, task) or float(np.linalg.norm(np.asarray(qpos)[indices] - start[indices])) >= MOVED

    entry.__name__ = f"{task.replace(' ', '_')}_moved"
    return entry


def stage_spec(tasks: list[str] | tuple[str, ...]) -> StageSpec[np.ndarray]:
    tasks = check_tasks(tasks)
    name = "kitchen-" + "-".join(t.replace(" ", "_") for t in tasks)
    instruction = ", then ".join(INSTRUCTIONS.get(t, t) for t in tasks)
    names = tuple(n for t in tasks for n in (f"reach {t}", t))
    entries = tuple(e for i, t in enumerate(tasks) for e in ((_moved(t), _done(t)) if i < len(tasks) - 1
                                                             else (_moved(t),)))
    return StageSpec(name, instruction, names, entries, None,
                     notes="per sub-task: reach until its object moves, then work it until done; "
                           "stage 2k: k sub-tasks done in order; success: all done")
