"""STDR where LeRobot users use SARM: progress parquet for RA-BC read by LeRobot's own `RABCWeights`,
and SARM subtask annotations (written the way LeRobot's annotation tool writes them) training STDR."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd
import pytest

from recipes import label_progress, train_reward
from stdr_data import contract as C
from stdr_data.annotate.apply import frame_table, named_labels
from stdr_data.annotate.run import annotate_dataset
from stdr_data.episode_columns import episode_files, read_episode_table


def test_progress_parquet_in_sarm_layout_read_by_lerobot_rabc(tiny_model, pick_place_dataset, tmp_path):
    from lerobot.rewards.sarm.rabc import RABCWeights

    path, _, _, cache = tiny_model
    out = tmp_path / "stdr_progress.parquet"
    label_progress.main(["--checkpoint", str(path), "--dataset", str(pick_place_dataset), "--out", str(out),
                         "--device", "cpu", "--cache-dir", str(cache)])
    df = pd.read_parquet(out)
    frames = frame_table(pick_place_dataset, [])
    assert list(df.columns[:4]) == ["index", "episode_index", "frame_index", "progress_sparse"]
    assert (df["index"].to_numpy() == frames["index"].to_numpy()).all(), "one row per frame, sorted by index"
    assert df["progress_sparse"].between(0, 1).all() and df["progress_sparse"].dtype == np.float32
    assert df["stage_index"].between(0, 3).all()

    import pyarrow.parquet as pq

    assert pq.read_schema(out).metadata[b"reward_model_path"] == str(path).encode()
    weights = RABCWeights(out, chunk_size=5, head_mode="sparse", device="cpu")
    assert len(weights.progress_lookup) == len(df)
    w, stats = weights.compute_batch_weights({"index": np.arange(8)})
    assert w.shape == (8,) and np.isfinite(w.numpy()).all()
    with pytest.raises(SystemExit, match="--overwrite"):
        label_progress.main(["--checkpoint", str(path), "--dataset", str(pick_place_dataset), "--out", str(out)])


def write_sarm_annotations(root, annotations: dict[int, list[tuple[str, float, float]]], fps: int) -> None:
    """What lerobot.data_processing.sarm_annotations.subtask_annotation.save_annotations_to_dataset
    writes (that module needs transformers + a Qwen3-VL to import): per-episode sparse_subtask_*
    columns plus the legacy unprefixed ones, frames = int(seconds * fps), and the stage priors."""
    names = ["subtask_names", "subtask_start_times", "subtask_end_times", "subtask_start_frames",
             "subtask_end_frames"]
    for path in episode_files(root):
        df = pd.read_parquet(path)
        for col in [f"sparse_{n}" for n in names] + names:
            df[col] = None
        for i in df.index:
            ep = int(df.loc[i, "episode_index"])
            if ep not in annotations:
                continue
            subs = annotations[ep]
            values = [[s[0] for s in subs], [s[1] for s in subs], [s[2] for s in subs],
                      [int(s[1] * fps) for s in subs], [int(s[2] * fps) for s in subs]]
            for n, v in zip(names, values, strict=True):
                df.at[i, f"sparse_{n}"] = v
                df.at[i, n] = v
        df.to_parquet(path, engine="pyarrow", compression="snappy")
    (root / "meta" / C.SARM_PROPORTIONS_FILE).write_text(json.dumps({"approach": 0.6, "push": 0.4}))


def test_sarm_annotated_dataset_trains_stdr(button_copy, tmp_path):
    table = read_episode_table(button_copy)
    fps = int(json.loads((button_copy / "meta" / "info.json").read_text())["fps"])
    experts = [int(e) for e in table.index if table.loc[e, C.EPISODE_KIND] == "expert"]
    ann = {e: [("approach", 0.0, 0.25), ("push", 0.3, (int(table.loc[e, "length"]) - 1) / fps)] for e in experts}
    write_sarm_annotations(button_copy, ann, fps)

    args = argparse.Namespace(dataset=str(button_copy), annotator="sarm", name=None)
    report = annotate_dataset(args)
    assert report["stage_names"] == ["approach", "push"]
    labels = named_labels(button_copy, None)
    for e in experts:
        expected = np.where(np.arange(len(labels[e])) <= int(0.3 * fps) - 1, 0, 1)  # the gap keeps "approach"
        assert (labels[e] == expected).all()

    ckpt = train_reward.main(["--dataset", str(button_copy), "--out", str(tmp_path / "ckpt"), "--labels", "active",
                              "--steps", "10", "--window", "4", "--device", "cpu", "--no-consistency",
                              "--cache-dir", str(tmp_path / "cache")])
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["stage_names"] == ["approach", "push"] and cfg["label_source"] == "sarm"


def test_sarm_import_names_what_is_missing(button_copy):
    args = argparse.Namespace(dataset=str(button_copy), annotator="sarm", name=None)
    for path in episode_files(button_copy):  # a dataset without any SARM columns
        df = pd.read_parquet(path)
        df.drop(columns=[c for c in df.columns if "subtask" in c]).to_parquet(path)
    with pytest.raises(ValueError, match="no SARM subtask annotations"):
        annotate_dataset(args)
