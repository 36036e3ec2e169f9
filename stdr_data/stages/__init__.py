"""Task stage definitions: the names and K of each task's stages, and ground truth from simulator state.

A stage definition is an ordered list of stage names plus, for every stage after the first, an entry
condition evaluated on privileged simulator state. `StageTracker` turns those conditions into labels
that are monotone and cover every frame by construction: the stage only ever advances, one entry at a
time, and every frame gets the current stage. This is the yardstick annotation and the reward model
are measured against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class StageSpec[P]:
    """Stages of one task; P is the platform's privileged-state snapshot (a "probe").

    `entries[k-1](probe, start)` says whether stage k may begin, given the current probe and the
    probe at episode start. `grasp_stage` is the stage the grasp gate guards: stages after it are
    only reachable while the object is held (the entry conditions themselves require the grasp).
    """

    task: str
    instruction: str
    names: tuple[str, ...]
    entries: tuple[Callable[[P, P], bool], ...]
    grasp_stage: int | None = None
    notes: str = ""

    def __post_init__(self) -> None:
        if len(self.names) < 1:
            raise ValueError(f"{self.task}: a task needs at least one stage")
        if len(self.entries) != len(self.names) - 1:
            raise ValueError(f"{self.task}: {len(self.names)} stages need {len(self.names) - 1} entry conditions, "
                             f"got {len(self.entries)}")
        if self.grasp_stage is not None and not 0 <= self.grasp_stage < len(self.names) - 1:
            raise ValueError(f"{self.task}: grasp_stage {self.grasp_stage} must be a stage that has a successor")

    @property
    def num_stages(self) -> int:
        return len(self.names)

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "instruction": self.instruction,
            "stage_names": list(self.names),
            "num_stages": self.num_stages,
            "grasp_stage": self.grasp_stage,
            "notes": self.notes,
        }


class StageTracker[P]:
    """Monotone online labelling: advance while the next stage's entry condition holds."""

    def __init__(self, spec: StageSpec[P]) -> None:
        self.spec = spec
        self.stage = 0
        self._start: P | None = None

    def reset(self, start: P) -> int:
        self._start = start
        self.stage = 0
        return self.update(start)

    def update(self, probe: P) -> int:
        assert self._start is not None, "call reset() first"
        last = self.spec.num_stages - 1
        while self.stage < last and self.spec.entries[self.stage](probe, self._start):
            self.stage += 1
        return self.stage
