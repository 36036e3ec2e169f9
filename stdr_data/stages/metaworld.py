"""MetaWorld v3 stage definitions, from privileged simulator state.

The paper's 8-task benchmark has hand-written definitions below; every other v3 task gets the
generic two-stage definition (reach -> manipulate). Thresholds are in metres and were read off the
scripted experts' trajectories (``metaworld.policies``): e.g. on pick-place the hand is within 3 cm
of the puck when the expert starts closing, and the puck rises 2 cm once it is held.

| task               | K | stages                              | grasp stage |
|--------------------|---|-------------------------------------|-------------|
| pick-place-v3      | 4 | reach, grasp, move, place           | grasp       |
| stick-push-v3      | 4 | reach, grasp, carry, push           | grasp       |
| peg-insert-side-v3 | 4 | reach, grasp, carry, insert         | grasp       |
| coffee-push-v3     | 3 | reach, grasp, push                  | grasp       |
| button-press-v3    | 2 | reach, press                        | -           |
| window-open-v3     | 2 | reach, slide                        | -           |
| drawer-open-v3     | 2 | reach, pull                         | -           |
| door-open-v3       | 2 | reach, open                         | -           |
| any other v3 task  | 2 | reach, manipulate                   | -           |
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stdr_data.stages import StageSpec

MOVED = 0.01  # an object "responds" once it is 1 cm from where it started
NEAR = 0.03  # the hand is at the object (MetaWorld's own near_object radius on pick-place)
LIFTED = 0.02  # a held object is lifted once 2 cm above its start


@dataclass(frozen=True)
class MetaWorldProbe:
    """Privileged state at one frame."""

    tcp: np.ndarray  # tool centre point (between the fingers)
    obj: np.ndarray  # main object position (first three of _get_pos_objects)
    obj2: np.ndarray | None  # second object, where the task has one (e.g. the thermos in stick-push)
    goal: np.ndarray
    grasp: bool  # both finger pads touch the task's grasp object


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


def _at_object(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return _dist(p.tcp, p.obj) <= NEAR


def _object_moved(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return _dist(p.obj, s.obj) >= MOVED


def _held_and_lifted(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return p.grasp and p.obj[2] - s.obj[2] >= LIFTED


def _held_and_moved(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return p.grasp and _object_moved(p, s)


def _near_goal(radius: float):
    def entry(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
        return _dist(p.obj, p.goal) <= radius

    return entry


def _second_object_moved(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return p.obj2 is not None and s.obj2 is not None and _dist(p.obj2, s.obj2) >= MOVED


def _peg_aligned_with_hole(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    # The expert's own insert phase: the peg's y/z within 3 cm of the hole's.
    return p.grasp and float(np.linalg.norm(p.obj[1:] - np.array([p.goal[1], 0.16]))) <= 0.03


# (stage names, entry conditions, grasp stage, grasp body, instruction)
_DEFINITIONS: dict[str, tuple[tuple[str, ...], tuple, int | None, str | None, str]] = {
    "pick-place-v3": (
        ("reach", "grasp", "move", "place"),
        (_at_object, _held_and_lifted, _near_goal(0.10)),
        1, "obj", "pick up the puck and place it at the goal",
    ),
    "stick-push-v3": (
        ("reach", "grasp", "carry", "push"),
        (_at_object, _held_and_moved, _second_object_moved),
        1, "stick", "grasp the stick and push the thermos to the goal with it",
    ),
    "peg-insert-side-v3": (
        ("reach", "grasp", "carry", "insert"),
        (_at_object, _held_and_lifted, _peg_aligned_with_hole),
        1, "peg", "pick up the peg and insert it sideways into the hole",
    ),
    "coffee-push-v3": (
        ("reach", "grasp", "push"),
        (_at_object, _held_and_moved),
        1, "obj", "grasp the mug and push it under the coffee machine",
    ),
    "button-press-v3": (("reach", "press"), (_object_moved,), None, None, "press the button"),
    "window-open-v3": (("reach", "slide"), (_object_moved,), None, None, "slide the window open"),
    "drawer-open-v3": (("reach", "pull"), (_object_moved,), None, None, "pull the drawer open"),
    "door-open-v3": (("reach", "open"), (_object_moved,), None, None, "open the door"),
}
BENCHMARK_TASKS: tuple[str, ...] = tuple(_DEFINITIONS)


def _generic_entry(p: MetaWorldProbe, s: MetaWorldProbe) -> bool:
    return _object_moved(p, s) or _at_object(p, s)


def stage_spec(task: str) -> StageSpec[MetaWorldProbe]:
    """The stage definition of a MetaWorld v3 task (generic reach -> manipulate when not listed)."""
    if task in _DEFINITIONS:
        names, entries, grasp_stage, _, instruction = _DEFINITIONS[task]
        return StageSpec(task, instruction, names, entries, grasp_stage)
    words = task.removesuffix("-v3").replace("-", " ")
    return StageSpec(task, words, ("reach", "manipulate"), (_generic_entry,), None,
                     notes="generic definition: the hand reaches the main object or the object moves")


def grasp_body(task: str) -> str | None:
    """Name of the MuJoCo body whose grasp `truth.grasp` reports (None: the task has no grasp)."""
    return _DEFINITIONS[task][3] if task in _DEFINITIONS else None


class MetaWorldProbeReader:
    """Reads `MetaWorldProbe`s from a SawyerXYZEnv; resolves geom ids once per environment."""

    def __init__(self, env, task: str) -> None:
        import mujoco

        self.env = env
        model = env.model
        pads = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("leftpad_geom", "rightpad_geom")]
        if min(pads) < 0:
            raise RuntimeError(f"{task}: MetaWorld model has no finger pad geoms (leftpad_geom/rightpad_geom)")
        self._left, self._right = pads
        body = grasp_body(task)
        self._object_geoms: np.ndarray | None = None
        if body is not None:
            body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
            if body_id < 0:
                raise RuntimeError(f"{task}: grasp body {body!r} not found in the MetaWorld model")
            # The body and everything attached below it.
            ids = {body_id}
            for b in range(model.nbody):
                parent = b
                while parent > 0 and parent not in ids:
                    parent = int(model.body_parentid[parent])
                if parent in ids:
                    ids.add(b)
            self._object_geoms = np.flatnonzero(np.isin(model.geom_bodyid, list(ids)))

    def _pads_touch_object(self) -> bool:
        if self._object_geoms is None:
            return False
        data = self.env.data
        n = data.ncon
        if n == 0:
            return False
        g1 = data.contact.geom1[:n]
        g2 = data.contact.geom2[:n]
        on_obj1 = np.isin(g1, self._object_geoms)
        on_obj2 = np.isin(g2, self._object_geoms)

        def touches(pad: int) -> bool:
            return bool(np.any(((g1 == pad) & on_obj2) | ((g2 == pad) & on_obj1)))

        return touches(self._left) and touches(self._right)

    def read(self) -> MetaWorldProbe:
        env = self.env
        objs = np.asarray(env._get_pos_objects(), dtype=np.float64).copy()
        return MetaWorldProbe(
            tcp=np.asarray(env.tcp_center, dtype=np.float64).copy(),
            obj=objs[:3],
            obj2=objs[3:6] if objs.size >= 6 else None,
            goal=np.asarray(env._target_pos, dtype=np.float64).copy(),
            grasp=self._pads_touch_object(),
        )
