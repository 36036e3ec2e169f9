"""Round trip of converted MetaWorld datasets: what LeRobot reads back, and the truth labels in it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from stdr_data import contract as C
from stdr_data.episode_columns import read_episode_table
from stdr_data.info import dataset_summary, format_summary
from stdr_data.segments import Segment, check_monotone_labels, segments_to_labels
from stdr_data.stages.metaworld import LIFTED, MOVED, stage_spec

from .conftest import SIZE


def _load(root) -> LeRobotDataset:
    return LeRobotDataset("stdr/test", root=root)


def _frames(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    """Non-video columns of the whole dataset as numpy arrays (no video decoding)."""
    hf = ds.hf_dataset.with_format("numpy")
    keys = [k for k in hf.column_names if not k.startswith(C.IMAGE_PREFIX)]
    return {k: np.asarray(hf[k]) for k in keys}


def test_round_trip_features_and_episodes(pick_place_dataset):
    ds = _load(pick_place_dataset)
    assert ds.num_episodes == 3
    f = ds.meta.features
    for cam in ("corner", "corner2"):
        assert f[C.image_key(cam)]["dtype"] == "video"
        assert tuple(f[C.image_key(cam)]["shape"]) == (SIZE, SIZE, 3)
    assert f[C.STATE]["dtype"] == "float32" and tuple(f[C.STATE]["shape"]) == (39,)
    assert f[C.ACTION]["dtype"] == "float32" and tuple(f[C.ACTION]["shape"]) == (4,)
    for key, dtype in ((C.REWARD, "float32"), (C.SUCCESS, "bool"), (C.DONE, "bool"),
                       (C.TRUTH_STAGE, "int64"), (C.TRUTH_GRASP, "bool")):
        assert f[key]["dtype"] == dtype, key

    item = ds[0]
    assert item[C.image_key("corner")].shape == (3, SIZE, SIZE)  # decoded from the mp4
    assert item[C.TRUTH_STAGE].dtype == torch.int64
    assert item["task"] == "pick up the puck and place it at the goal"

    table = read_episode_table(pick_place_dataset)
    assert table[C.EPISODE_KIND].tolist() == ["expert", "expert", "random"]
    assert table[C.EPISODE_SUCCESS].tolist() == [True, True, False]
    assert table[C.EPISODE_ANNOTATOR].tolist() == ["truth"] * 3
    assert table[C.EPISODE_SEED].nunique() == 3


def test_done_and_success_flags(pick_place_dataset):
    ds = _load(pick_place_dataset)
    cols = _frames(ds)
    for ep in range(ds.num_episodes):
        m = cols["episode_index"] == ep
        done = cols[C.DONE][m].reshape(-1)
        assert done[-1] and not done[:-1].any()
    expert = cols["episode_index"] < 2
    # Experts stop `tail` (10) frames after the first success.
    for ep in (0, 1):
        success = cols[C.SUCCESS][cols["episode_index"] == ep].reshape(-1)
        first = int(np.argmax(success))
        assert success[first] and len(success) - 1 - first == 10
    assert not cols[C.SUCCESS][~expert].any()


def _wood_rows(img: np.ndarray) -> tuple[float, float]:
    """Fraction of wood-coloured (table) pixels and their mean row, as a fraction of the height."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    mask = (r - b > 0.08) & (r - b < 0.35) & (g - b > 0.02) & (r < 0.75)
    rows = np.nonzero(mask)[0]
    return float(mask.mean()), float(rows.mean() / img.shape[0]) if rows.size else float("nan")


def test_images_are_upright(pick_place_dataset):
    """The wooden table sits in the lower part of the frame (upside down it sits in the upper part)."""
    item = _load(pick_place_dataset)[0]
    for cam in ("corner", "corner2"):
        img = item[C.image_key(cam)].permute(1, 2, 0).numpy()  # decoded from the mp4, H,W,C in [0,1]
        fraction, row = _wood_rows(img)
        assert fraction > 0.05, (cam, fraction)
        assert row > 0.6, (cam, row)
        assert _wood_rows(img[::-1, ::-1])[1] < 0.4  # the check can tell the two apart


def test_rotated_cameras_are_the_upside_down_ones():
    """A fixed camera needs turning exactly when its image 'up' axis points down in the world."""
    import mujoco

    from stdr_data.render import ROTATED_CAMERAS
    from stdr_data.sources.metaworld import MetaWorldConfig, MetaWorldSource

    with MetaWorldSource(MetaWorldConfig("reach-v3", size=16)) as src:
        model, data = src.env.model, src.env.data
        mujoco.mj_forward(model, data)
        for cam in ("corner", "corner2", "corner3", "corner4"):
            up_z = data.cam_xmat[model.camera(cam).id].reshape(3, 3)[2, 1]  # camera y axis, world z
            assert (up_z < 0) == (cam in ROTATED_CAMERAS), (cam, up_z)


def test_truth_stages_monotone_complete_and_in_sarm_columns(pick_place_dataset, button_dataset):
    for root, task in ((pick_place_dataset, "pick-place-v3"), (button_dataset, "button-press-v3")):
        spec = stage_spec(task)
        ds = _load(root)
        cols = _frames(ds)
        table = read_episode_table(root)
        for ep in range(ds.num_episodes):
            m = cols["episode_index"] == ep
            labels = cols[C.TRUTH_STAGE][m].reshape(-1)
            check_monotone_labels(labels, spec.num_stages, where=f"{task} episode {ep}")
            assert labels[0] == 0
            row = table.loc[ep]
            for prefix in ("", C.SPARSE_PREFIX, C.TRUTH_PREFIX):
                segs = [Segment(spec.names.index(n), int(s), int(e)) for n, s, e in zip(
                    row[f"{prefix}subtask_names"], row[f"{prefix}subtask_start_frames"],
                    row[f"{prefix}subtask_end_frames"], strict=True)]
                np.testing.assert_array_equal(segments_to_labels(segs, len(labels)), labels)
            if row[C.EPISODE_KIND] == "expert":
                assert labels[-1] == spec.num_stages - 1, "an expert reaches the last stage"
        props = json.loads((root / "meta" / C.SARM_PROPORTIONS_FILE).read_text())
        assert list(props) == list(spec.names) and abs(sum(props.values()) - 1) < 1e-6


def test_truth_stages_agree_with_privileged_state(pick_place_dataset, button_dataset):
    # pick-place: while moving/placing the puck is held and lifted; while reaching it has not moved.
    cols = _frames(_load(pick_place_dataset))
    for ep in (0, 1):
        m = cols["episode_index"] == ep
        stage = cols[C.TRUTH_STAGE][m].reshape(-1)
        puck = cols[C.STATE][m][:, 4:7]
        grasp = cols[C.TRUTH_GRASP][m].reshape(-1)
        move = stage == 2
        assert move.any() and grasp[move].all()
        assert (puck[move, 2] - puck[0, 2] >= LIFTED - 1e-3).all()
        assert (np.linalg.norm(puck[stage == 0] - puck[0], axis=1) < MOVED).all()
        assert not grasp[stage == 0].any()
    # button-press: the button moves only once pressing has begun.
    cols = _frames(_load(button_dataset))
    for ep in (0, 1):
        m = cols["episode_index"] == ep
        stage = cols[C.TRUTH_STAGE][m].reshape(-1)
        button = cols[C.STATE][m][:, 4:7]
        disp = np.linalg.norm(button - button[0], axis=1)
        assert (disp[stage == 0] < MOVED + 1e-3).all()
        assert disp[stage == 1].max() > 2 * MOVED


def test_grasp_labels_only_on_grasp_tasks(pick_place_dataset, button_dataset):
    pp = _frames(_load(pick_place_dataset))
    assert pp[C.TRUTH_GRASP][pp["episode_index"] < 2].sum() > 10
    bp = _frames(_load(button_dataset))
    assert not bp[C.TRUTH_GRASP].any()


def test_negatives_are_flagged(button_dataset):
    table = read_episode_table(button_dataset)
    neg = table[table[C.EPISODE_KIND] == "random"]
    assert len(neg) == 1 and int(neg["length"].iloc[0]) == 20 and not neg[C.EPISODE_SUCCESS].iloc[0]


def test_info_summary(pick_place_dataset):
    s = dataset_summary(pick_place_dataset)
    assert s["episodes_by_kind"] == {"expert": 2, "random": 1}
    assert s["cameras"] == {"corner": [SIZE, SIZE], "corner2": [SIZE, SIZE]}
    assert s["stage_names"] == ["reach", "grasp", "move", "place"] and s["fps"] == 80
    assert s["expert_attempts"] == 2 + s["expert_retries"]
    assert set(s["mean_truth_stage_frames_expert"]) == {"reach", "grasp", "move", "place"}
    text = format_summary(s)
    assert "K=4: reach -> grasp -> move -> place" in text and "expert 2, random 1" in text


@pytest.mark.parametrize("task", ["pick-place-v3", "button-press-v3"])
def test_lerobot_sarm_reads_our_segments(task, pick_place_dataset, button_dataset):
    """LeRobot's SARM stage lookup maps every frame to the stage we labelled."""
    from lerobot.rewards.sarm.sarm_utils import find_stage_and_tau

    root = pick_place_dataset if task == "pick-place-v3" else button_dataset
    spec = stage_spec(task)
    table = read_episode_table(root)
    cols = _frames(_load(root))
    props = json.loads((root / "meta" / C.SARM_PROPORTIONS_FILE).read_text())
    row = table.loc[0]
    labels = cols[C.TRUTH_STAGE][cols["episode_index"] == 0].reshape(-1)
    for t in range(len(labels)):
        stage, _ = find_stage_and_tau(t, len(labels), list(row["sparse_subtask_names"]),
                                      list(row["sparse_subtask_start_frames"]),
                                      list(row["sparse_subtask_end_frames"]), list(spec.names), props)
        assert stage == labels[t]
