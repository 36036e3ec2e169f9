"""Stage definitions and labelling: unit behaviour, and every benchmark task's experts end to end."""

from __future__ import annotations

import numpy as np
import pytest

from stdr_data.segments import (
    Segment,
    check_monotone_labels,
    labels_to_segments,
    sarm_columns,
    segments_to_labels,
    temporal_proportions,
)
from stdr_data.sources.metaworld import MetaWorldConfig, MetaWorldSource, check_task
from stdr_data.sources.simulator import episode_seed
from stdr_data.stages import StageSpec, StageTracker
from stdr_data.stages.metaworld import BENCHMARK_TASKS, stage_spec


def test_tracker_only_advances_and_can_skip_through_satisfied_stages():
    spec = StageSpec("toy", "toy", ("a", "b", "c"), (lambda p, s: p >= 1, lambda p, s: p >= 2))
    tr = StageTracker(spec)
    assert tr.reset(0) == 0
    assert [tr.update(p) for p in (0, 1, 0, 0, 2, 1)] == [0, 1, 1, 1, 2, 2]
    tr.reset(0)
    assert tr.update(5) == 2  # both entries hold: advance through b to c in one frame


def test_stage_spec_validation():
    with pytest.raises(ValueError, match="entry conditions"):
        StageSpec("t", "t", ("a", "b"), ())
    with pytest.raises(ValueError, match="grasp_stage"):
        StageSpec("t", "t", ("a", "b"), (lambda p, s: True,), grasp_stage=1)


def test_segments_round_trip_and_validation():
    labels = np.array([0, 0, 1, 1, 1, 3, 3])
    segs = labels_to_segments(labels)
    assert segs == [Segment(0, 0, 1), Segment(1, 2, 4), Segment(3, 5, 6)]
    np.testing.assert_array_equal(segments_to_labels(segs, 7), labels)
    with pytest.raises(ValueError, match="tile"):
        segments_to_labels([Segment(0, 0, 1), Segment(1, 3, 6)], 7)  # gap
    with pytest.raises(ValueError, match="cover"):
        segments_to_labels([Segment(0, 0, 1)], 7)  # short
    with pytest.raises(ValueError, match="backwards at frame 2"):
        check_monotone_labels(np.array([0, 1, 0]), 2)
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        check_monotone_labels(np.array([0, 2]), 2)
    cols = sarm_columns(labels, ["a", "b", "c", "d"], fps=10)
    assert cols["subtask_names"] == ["a", "b", "d"] and cols["subtask_end_frames"] == [1, 4, 6]
    assert cols["subtask_start_times"] == [0.0, 0.2, 0.5]
    props = temporal_proportions([labels], ["a", "b", "c", "d"])
    assert props == pytest.approx({"a": 2 / 7, "b": 3 / 7, "c": 0.0, "d": 2 / 7})


def test_any_v3_task_has_a_definition_and_unknown_tasks_list_valid_ones():
    assert stage_spec("reach-v3").names == ("reach", "manipulate")
    assert stage_spec("pick-place-v3").grasp_stage == 1
    with pytest.raises(ValueError, match="Did you mean drawer-open-v3"):
        check_task("drawer-opn-v3")


@pytest.mark.parametrize("task", BENCHMARK_TASKS)
def test_benchmark_experts_pass_through_every_stage_in_order(task):
    """One seeded expert per benchmark task (no rendering): success, and each stage is visited."""
    spec = stage_spec(task)
    with MetaWorldSource(MetaWorldConfig(task, size=16)) as src:
        ep = src.rollout("expert", episode_seed(0, "expert", 0), render=False)
    assert ep.succeeded
    labels = np.array(ep.truth_stage)
    check_monotone_labels(labels, spec.num_stages, where=task)
    segs = labels_to_segments(labels)
    assert [s.stage for s in segs] == list(range(spec.num_stages)), [(spec.names[s.stage], s.length) for s in segs]
    assert all(s.length >= 2 for s in segs), [(spec.names[s.stage], s.length) for s in segs]
    if spec.grasp_stage is not None:
        after = labels > spec.grasp_stage
        # Past the grasp stage the object is held (the expert may let go only at the very end).
        assert np.mean(np.array(ep.truth_grasp)[after]) > 0.8
    else:
        assert not any(ep.truth_grasp)


def test_episodes_are_reproducible_and_seeds_differ():
    with MetaWorldSource(MetaWorldConfig("pick-place-v3", size=16)) as src:
        a = src.rollout("expert", episode_seed(3, "expert", 1), render=False)
        src.rollout("random", episode_seed(3, "random", 0), render=False)  # a different episode in between
        b = src.rollout("expert", episode_seed(3, "expert", 1), render=False)
        c = src.rollout("expert", episode_seed(3, "expert", 2), render=False)
    np.testing.assert_array_equal(np.stack(a.state), np.stack(b.state))
    assert not np.allclose(a.state[0], c.state[0]), "different seeds give different initial configurations"
    assert len({episode_seed(0, k, s, r) for k in ("expert", "random") for s in range(5) for r in range(3)}) == 30
