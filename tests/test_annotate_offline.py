"""VLM-free annotators (oracle, change points on EfficientNet-Lite0 features) and scoring vs truth."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from stdr_data import contract as C
from stdr_data.annotate.apply import named_labels
from stdr_data.annotate.evaluate import episode_scores
from stdr_data.annotate.offline import optimal_segments
from stdr_data.cli import main as cli_main


def test_optimal_segments_recovers_piecewise_constant_boundaries():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(3, 8)) * 5
    x = np.concatenate([np.repeat(means[0:1], 10, 0), np.repeat(means[1:2], 25, 0), np.repeat(means[2:3], 7, 0)])
    x += rng.normal(scale=0.1, size=x.shape)
    assert optimal_segments(x, 3) == [0, 10, 35]
    assert optimal_segments(x, 1) == [0]
    with pytest.raises(ValueError):
        optimal_segments(x[:2], 3)


def test_episode_scores():
    true = np.array([0, 0, 0, 1, 1, 1, 2, 2])
    assert episode_scores(true, true) == {"frame_accuracy": 1.0, "boundary_error": 0.0, "k_pred": 3,
                                          "k_true": 3, "k_agree": True}
    s = episode_scores(np.array([0, 0, 1, 1, 1, 1, 2, 2]), true)
    assert s["frame_accuracy"] == 7 / 8 and s["boundary_error"] == 0.5
    s = episode_scores(np.array([0, 0, 0, 0, 1, 1, 1, 1]), true)  # K differs: nearest boundary
    assert not s["k_agree"] and s["boundary_error"] == 1.5  # true 3, 6 vs predicted 4


def test_oracle_copies_truth_and_scores_perfectly(button_copy, tmp_path, capsys):
    assert cli_main(["annotate", str(button_copy), "--annotator", "oracle"]) == 0
    active, truth = named_labels(button_copy, None), named_labels(button_copy, "truth")
    for ep in (0, 1):
        np.testing.assert_array_equal(active[ep], truth[ep])
    ds = LeRobotDataset("x", root=button_copy)
    assert ds.meta.features[C.STAGE]["dtype"] == "int64" and ds.meta.features[C.GRASP]["dtype"] == "bool"
    item = ds[0]
    assert item[C.STAGE] == item[C.TRUTH_STAGE] and item[C.GRASP] == item[C.TRUTH_GRASP]
    capsys.readouterr()
    out = tmp_path / "report.json"
    assert cli_main(["annotate-eval", str(button_copy), "--out", str(out)]) == 0
    assert "button-press-v3" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["overall"] == {"episodes": 2, "frame_accuracy": 1.0, "boundary_error_frames": 0.0,
                                 "k_agreement": 1.0}


def test_changepoint_then_reannotation_keeps_both_named_annotations(pick_place_dataset, tmp_path, capsys):
    ds_dir = tmp_path / "pp"
    shutil.copytree(pick_place_dataset, ds_dir)
    assert cli_main(["annotate", str(ds_dir), "--annotator", "changepoint", "--camera", "corner"]) == 0
    cp = named_labels(ds_dir, None)
    for ep in (0, 1):
        assert cp[ep][0] == 0 and np.all(np.diff(cp[ep]) >= 0) and cp[ep].max() == 3  # K=4 from the task
    meta = json.loads((ds_dir / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["annotator"] == "changepoint" and meta["active_labels"]["k"] == 4

    assert cli_main(["annotate", str(ds_dir), "--annotator", "oracle"]) == 0  # replaces stage_index
    np.testing.assert_array_equal(named_labels(ds_dir, None)[0], named_labels(ds_dir, "truth")[0])
    np.testing.assert_array_equal(named_labels(ds_dir, "changepoint")[0], cp[0])
    capsys.readouterr()
    assert cli_main(["annotate-eval", str(ds_dir), "--annotation", "changepoint"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("pick-place-v3")][0]
    acc = float(line.split()[3])
    assert 0.0 <= acc <= 1.0


def test_oracle_needs_truth(tmp_path, button_copy, capsys):
    from lerobot.datasets.dataset_tools import remove_feature

    no_truth = tmp_path / "real"
    remove_feature(LeRobotDataset("x", root=button_copy), C.TRUTH_STAGE, output_dir=no_truth, repo_id="x")
    for f in ("stdr.json",):
        shutil.copy(button_copy / "meta" / f, no_truth / "meta" / f)
    assert cli_main(["annotate", str(no_truth), "--annotator", "oracle"]) == 2
    assert "no 'truth.stage_index' column" in capsys.readouterr().err


def test_eval_without_labels_is_a_clear_error(button_copy, capsys):
    assert cli_main(["annotate-eval", str(button_copy)]) == 2
    assert "no active labels" in capsys.readouterr().err


def test_a_dataset_without_images_is_a_clear_error(button_copy, tmp_path, capsys):
    from lerobot.datasets.dataset_tools import remove_feature

    blind = tmp_path / "blind"
    remove_feature(LeRobotDataset("x", root=button_copy), C.image_key("corner"), output_dir=blind, repo_id="x")
    shutil.copy(button_copy / "meta" / C.STDR_META_FILE, blind / "meta" / C.STDR_META_FILE)
    assert cli_main(["annotate", str(blind), "--annotator", "changepoint"]) == 2
    assert "has no images to annotate" in capsys.readouterr().err
