"""Labels without a VLM (proprio, visual+proprio, task stage names), scripted near-miss failures,
the near-miss reward report, the frame-content feature cache and the grasp-stage mapping (issue 18),
on real MetaWorld datasets at tiny sizes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from stdr_data import contract as C
from stdr_data.annotate.apply import frame_table, named_labels
from stdr_data.annotate.evaluate import episode_scores
from stdr_data.annotate.proprio import LAYOUTS, ProprioLayout, anchored_segments, grasp_labels, gripper_events, signals
from stdr_data.cli import main as cli_main
from stdr_data.convert import convert_metaworld
from stdr_data.episode_columns import read_episode_table
from stdr_data.sources.metaworld import MetaWorldConfig

SIZE = 64


@pytest.fixture(autouse=True)
def _private_feature_cache(tmp_path, monkeypatch):
    """changepoint / visual+proprio read frame embeddings through the feature cache: keep it per test."""
    monkeypatch.setenv("STDR_CACHE_DIR", str(tmp_path / "stdr-cache"))


@pytest.fixture(scope="session")
def pick_failures(tmp_path_factory) -> Path:
    """pick-place-v3: 2 experts + 1 random + 1 near miss of each of stop-early and drop (seed 5)."""
    out = tmp_path_factory.mktemp("mw") / "pp-failures"
    cfg = MetaWorldConfig("pick-place-v3", size=SIZE, negative_length=20, failure_length=60)
    return convert_metaworld(cfg, out, episodes=2, negatives=1, seed=5, progress=False, background_writer=False,
                             failures=1, failure_kinds=("stop-early", "drop"))


# -- proprio signals ----------------------------------------------------------------------------

def test_gripper_events_grasp_labels_and_anchored_boundaries():
    t = np.arange(40, dtype=float)
    arm = np.stack([np.minimum(t, 20) / 20, np.maximum(t - 20, 0) / 20, np.zeros(40)], axis=1)
    opening = np.where(t < 20, 1.0, np.maximum(0.4, 1.0 - 0.1 * (t - 20)))  # closes on an object, stops at 0.4
    state = np.concatenate([arm, opening[:, None]], axis=1)
    action = np.zeros((40, 4))
    action[20:, 3] = 1.0  # MetaWorld: +1 closes
    sig = signals(state, action, LAYOUTS["metaworld"])
    assert gripper_events(sig) == [20]
    held = grasp_labels(sig)
    assert not held[:20].any() and held[27:].all() and not held[21]  # closing fingers are not a grasp yet
    x = np.concatenate([np.zeros((20, 1)), np.ones((20, 1))]) + 0.01 * np.sin(t)[:, None]
    assert anchored_segments(x, 2, [20]) == [0, 20]
    assert anchored_segments(x, 3, [20])[1:].count(20) == 1  # the anchor is kept, one more boundary placed
    # a robot outside the registry: gripper column 3, no command read
    other = signals(state, None, ProprioLayout(gripper_index=3))
    assert other.command is None and other.arm.shape == (40, 3) and gripper_events(other) in ([23], [24])  # half closed
    with pytest.raises(ValueError, match="--gripper-index 9"):
        signals(state, None, ProprioLayout(gripper_index=9))


# -- annotators through the CLI -------------------------------------------------------------------

def test_proprio_labels_keep_the_task_names_and_gripper_grasp(pick_copy, capsys):
    assert cli_main(["annotate", str(pick_copy), "--annotator", "proprio"]) == 0
    meta = json.loads((pick_copy / "meta" / C.STDR_META_FILE).read_text())
    active = meta["active_labels"]
    assert active["annotator"] == "proprio" and active["stage_names"] == ["reach", "grasp", "move", "place"]
    assert active["grasp_stage"] == 1 and active["grasp_source"].startswith("gripper")
    labels, truth = named_labels(pick_copy, None), named_labels(pick_copy, "truth")
    for ep in (0, 1):
        assert labels[ep][0] == 0 and labels[ep].max() == 3 and np.all(np.diff(labels[ep]) >= 0)
        # the gripper's close command and the arm's motion put the boundaries near the truth's
        assert episode_scores(labels[ep], truth[ep])["frame_accuracy"] >= 0.75
    frames = frame_table(pick_copy, [C.GRASP, C.TRUTH_GRASP])
    grasp = np.stack(frames[C.GRASP].to_numpy()).ravel()
    contact = np.stack(frames[C.TRUTH_GRASP].to_numpy()).ravel()
    experts = frames["episode_index"].isin([0, 1]).to_numpy()
    assert grasp[experts].any() and np.mean(grasp[experts] == contact[experts]) >= 0.85
    capsys.readouterr()
    assert cli_main(["info", str(pick_copy)]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if "mean active stage length" in ln][0]
    assert all(float(v.split()[1]) > 0 for v in line.split(":", 1)[1].split(","))


def test_changepoint_with_the_tasks_k_uses_its_names_and_info_counts_them(button_copy, capsys):
    """issue 16 #12: button-press K=2 -> reach, press (not stage_1, stage_2), info lengths not 0."""
    assert cli_main(["annotate", str(button_copy), "--annotator", "changepoint"]) == 0
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["stage_names"] == ["reach", "press"]
    assert json.loads((button_copy / "meta" / C.SARM_PROPORTIONS_FILE).read_text()).keys() == {"reach", "press"}
    capsys.readouterr()
    assert cli_main(["info", str(button_copy)]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if "mean active stage length" in ln][0]
    reach, press = (float(v.split()[1]) for v in line.split(":", 1)[1].split(","))
    assert reach > 0 and press > 0
    assert cli_main(["annotate", str(button_copy), "--annotator", "proprio", "--k", "3"]) == 0
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["stage_names"] == ["stage_1", "stage_2", "stage_3"]  # K differs: no task names


def test_visual_proprio_and_the_fallback_without_state(button_copy, tmp_path, capsys):
    from lerobot.datasets.dataset_tools import remove_feature

    assert cli_main(["annotate", str(button_copy), "--annotator", "visual+proprio"]) == 0
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["annotator"] == "visual+proprio" and "pca_dims" in meta["active_labels"]
    lab = named_labels(button_copy, None)
    assert all(lab[e].max() == 1 and lab[e][0] == 0 for e in (0, 1))

    blind = tmp_path / "stateless"
    remove_feature(LeRobotDataset("x", root=button_copy), C.STATE, output_dir=blind, repo_id="x")
    shutil.copy(button_copy / "meta" / C.STDR_META_FILE, blind / "meta" / C.STDR_META_FILE)
    capsys.readouterr()
    assert cli_main(["annotate", str(blind), "--annotator", "proprio"]) == 0
    out = capsys.readouterr().out
    assert "no 'observation.state' column" in out and "fell back to the visual change-point annotator" in out
    meta = json.loads((blind / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["fallback"] == "changepoint (no state)"
    # --state-key naming a column the dataset does not have: the same fallback, naming it
    capsys.readouterr()
    assert cli_main(["annotate", str(button_copy), "--annotator", "proprio", "--state-key", "observation.joints"]) == 0
    assert "no 'observation.joints' column" in capsys.readouterr().out


def test_grasp_gate_stays_on_for_annotator_labels(pick_copy, capsys):
    """The gate used to be off whenever labels came from an annotator (names stage_1..K)."""
    from recipes.train_reward import Args, build_config

    assert cli_main(["annotate", str(pick_copy), "--annotator", "changepoint", "--camera", "corner"]) == 0
    cfg, _, _ = build_config(Args(dataset=pick_copy), "cpu")
    assert cfg.grasp_stage == 1 and cfg.gate_grasp and "grasp gate: on, stage 1" in capsys.readouterr().out
    assert cli_main(["annotate", str(pick_copy), "--annotator", "proprio", "--k", "3"]) == 0
    cfg, _, _ = build_config(Args(dataset=pick_copy), "cpu")
    # K differs from the task's: the proprio annotation's own grasp stage (the stage its close event starts)
    assert cfg.grasp_stage == 1 and cfg.stage_names == ["stage_1", "stage_2", "stage_3"]
    cfg, _, _ = build_config(Args(dataset=pick_copy, labels="truth"), "cpu")
    assert cfg.grasp_stage == 1


def test_button_press_has_no_grasp_gate_and_says_so(button_copy, capsys):
    from recipes.train_reward import Args, build_config

    assert cli_main(["annotate", str(button_copy), "--annotator", "proprio"]) == 0
    capsys.readouterr()
    cfg, _, _ = build_config(Args(dataset=button_copy), "cpu")
    assert cfg.grasp_stage is None and "grasp gate: off" in capsys.readouterr().out


# -- near-miss failures ---------------------------------------------------------------------------

def test_near_miss_failures_are_stored_with_truth_and_their_own_seeds(pick_failures):
    table = read_episode_table(pick_failures)
    kinds = list(table[C.EPISODE_KIND])
    assert kinds == ["expert", "expert", "random", "failure", "failure"]
    assert list(table[C.EPISODE_FAILURE_KIND]) == ["", "", "", "stop-early", "drop"]
    assert not table[C.EPISODE_SUCCESS].iloc[3:].any()
    assert set(table[C.EPISODE_SEED].iloc[3:]).isdisjoint(table[C.EPISODE_SEED].iloc[:2])
    truth = named_labels(pick_failures, "truth")
    frames = frame_table(pick_failures, [C.SUCCESS, C.TRUTH_GRASP])
    for ep in (3, 4):
        g = frames[frames.episode_index == ep]
        assert len(g) == 60 and not np.stack(g[C.SUCCESS].to_numpy()).any()
    assert truth[3].max() < 3  # stopped before the last stage was done: never placed
    drop = frame_table(pick_failures, [C.TRUTH_GRASP]).query("episode_index == 4")
    held = np.stack(drop[C.TRUTH_GRASP].to_numpy()).ravel()
    assert held.any() and not held[-10:].any() and truth[4].max() >= 2  # held, lifted, then let go


def test_failure_kinds_are_checked_per_task(tmp_path, capsys):
    out = tmp_path / "x"
    args = ["convert", "metaworld", "--task", "button-press-v3", "--episodes", "1", "--negatives", "0", "--size",
            "32", "--out", str(out), "--failures", "1"]
    assert cli_main([*args, "--failure-kinds", "miss-grasp"]) == 2
    assert "miss-grasp make(s) no sense for button-press-v3" in capsys.readouterr().err
    assert cli_main([*args, "--failure-kinds", "sideways"]) == 2
    assert "unknown kind(s) ['sideways']" in capsys.readouterr().err
    assert not out.exists()


def test_near_miss_report_on_known_scores():
    from recipes.eval_reward import near_miss_report
    from stdr_models.features import EpisodeData

    def ep(i, kind, truth, fk=""):
        n = len(truth)
        return EpisodeData(i, kind, {"plain": np.zeros((n, 1))}, None, None, np.asarray(truth), np.zeros(n, bool), fk)

    eps = [ep(0, "expert", [0, 0, 1, 1]), ep(1, "expert", [0, 1, 1, 1]), ep(2, "random", [0, 0, 0, 0]),
           ep(3, "failure", [0, 0, 1, 1], "drop"), ep(4, "failure", [0, 0, 0, 0], "miss-grasp")]
    scores = {0: {"reward": np.array([.1, .3, .6, .9]), "stage": np.array([0, 0, 1, 1])},
              1: {"reward": np.array([.1, .5, .7, .8]), "stage": np.array([0, 1, 1, 1])},
              2: {"reward": np.zeros(4), "stage": np.zeros(4, int)},
              3: {"reward": np.array([.1, .3, .6, .6]), "stage": np.array([0, 1, 1, 1])},  # one frame early
              4: {"reward": np.array([.1, .6, .7, .7]), "stage": np.array([0, 1, 1, 1])}}  # paid for a grasp it missed
    rep = near_miss_report(scores, eps, num_stages=2)
    drop, miss = rep["by_kind"]["drop"], rep["by_kind"]["miss-grasp"]
    assert drop["auroc_final_reward"] == 1.0 and drop["auroc_mean_reward"] == 1.0
    # mean rewards: experts .475 and .525, the missed grasp .525: below one, tied with the other
    assert miss["auroc_final_reward"] == 1.0 and miss["auroc_mean_reward"] == 0.25
    assert drop["frames_above_truth_stage"] == 0.25 and miss["frames_above_truth_stage"] == 0.75
    assert miss["frames_reward_above_truth_stage"] == 0.75  # rewards .6, .7, .7 above stage 0's ceiling .5
    assert drop["reward_at_furthest_stage"] == 0.6 and drop["expert_reward_at_that_stage"] == pytest.approx(0.85)
    assert rep["all"]["episodes"] == 2 and rep["auroc_expert_vs_random"] == 1.0


def test_eval_reward_reports_near_misses(tiny_model, pick_failures, tmp_path):
    from recipes import eval_reward

    path, _, _, cache = tiny_model
    report = eval_reward.main(["--checkpoint", str(path), "--dataset", str(pick_failures), "--out",
                               str(tmp_path / "eval"), "--cache-dir", str(cache), "--device", "cpu"])
    near = report["near_miss"]
    assert set(near["by_kind"]) == {"stop-early", "drop"}
    for k in near["by_kind"].values():
        assert k["episodes"] == 1 and 0 <= k["frames_above_truth_stage"] <= 1
    saved = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert saved["near_miss"]["by_kind"]["drop"] == near["by_kind"]["drop"]


# -- feature cache keyed by the frames ------------------------------------------------------------

def test_annotating_does_not_force_re_encoding(button_copy, tmp_path, monkeypatch):
    from stdr_models import features
    from stdr_models.features import encode_dataset, frames_fingerprint

    cache = tmp_path / "cache"
    kw = {"encoder": "efficientnet-lite0", "pretrained": True, "image_size": SIZE, "camera": "corner",
          "views": ("plain", "weak1"), "cache_dir": cache, "progress": False}
    first = encode_dataset(button_copy, **kw)
    before = frames_fingerprint(button_copy, "corner")
    dataset_fp = features.dataset_fingerprint(button_copy)
    assert cli_main(["annotate", str(button_copy), "--annotator", "oracle"]) == 0
    assert features.dataset_fingerprint(button_copy) != dataset_fp  # the labels changed the data files
    assert frames_fingerprint(button_copy, "corner") == before  # the frames did not

    def no_encoding(*a, **k):
        raise AssertionError("re-encoded after annotate")

    monkeypatch.setattr("stdr_models.encoders.FrozenEncoder", no_encoding)
    again = encode_dataset(button_copy, **kw)
    for v in ("plain", "weak1"):
        np.testing.assert_array_equal(again[v][0], first[v][0])


def test_the_consistency_bank_draws_new_augmentations():
    from stdr_models.features import VIEWS, augment

    frames = np.random.default_rng(0).integers(0, 255, size=(3, 32, 32, 3), dtype=np.uint8)
    assert {"weak", "strong", "weak1", "strong1"} <= set(VIEWS)
    assert not np.array_equal(augment(frames, "strong", 7), augment(frames, "strong1", 7))
    np.testing.assert_array_equal(augment(frames, "weak", 7), augment(frames, "weak", 7))


def test_rank_pairs_span_the_segment():
    import torch

    from stdr_models.configuration_stdr import STDRConfig
    from stdr_models.modeling_stdr import STDRRewardModel
    from stdr_models.training import _segment_rank_loss, stage_progress

    with pytest.raises(ValueError, match="rank_pairs"):
        STDRConfig(stage_names=["a", "b"], rank_pairs="window")
    cfg = STDRConfig(stage_names=["a", "b"], feature_dim=8, proj_dim=4, window=2)
    model = STDRRewardModel(cfg)
    stage = np.r_[np.zeros(40, int), np.ones(5, int)]
    labels = [(stage, stage_progress(stage))]
    feats = [torch.randn(45, 8)]
    seen = []
    orig = model.progress.forward

    def spy(f, s):
        seen.append(f)
        return orig(f, s)

    model.progress.forward = spy
    loss = _segment_rank_loss(model, np.random.default_rng(0), [(0, 0)] * 20, labels, feats, 0.05, "cpu")
    assert loss.ndim == 0 and loss >= 0
    early, late = seen
    gaps = [int((late[i] == feats[0]).all(1).nonzero()[0]) - int((early[i] == feats[0]).all(1).nonzero()[0])
            for i in range(len(early))]
    assert min(gaps) > 0 and max(gaps) > 7  # i < j, and pairs further apart than a clip allows


def test_grasp_labels_come_from_the_same_source_as_the_stage_labels(pick_copy):
    """--labels truth trains the gate on the simulator's contacts, annotator labels on the annotation's
    gripper-derived grasp (they differ on some frames, so loading the wrong one would show)."""
    from stdr_models.features import load_episodes

    assert cli_main(["annotate", str(pick_copy), "--annotator", "proprio"]) == 0
    frames = frame_table(pick_copy, [C.GRASP, C.TRUTH_GRASP])
    grasp = {int(e): np.stack(g[C.GRASP].to_numpy()).ravel().astype(bool) for e, g in frames.groupby("episode_index")}
    contact = {int(e): np.stack(g[C.TRUTH_GRASP].to_numpy()).ravel().astype(bool)
               for e, g in frames.groupby("episode_index")}
    assert any((grasp[e] != contact[e]).any() for e in grasp)
    kw = {"encoder": "efficientnet-lite0", "pretrained": True, "image_size": SIZE, "camera": "corner",
          "progress": False}
    for labels, expected in (("truth", contact), ("active", grasp)):
        for e in load_episodes(pick_copy, labels=labels, **kw):
            np.testing.assert_array_equal(e.grasp, expected[e.episode], err_msg=f"--labels {labels}")
