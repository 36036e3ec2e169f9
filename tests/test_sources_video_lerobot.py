"""Real videos (two DROID clips) and existing LeRobot datasets as sources."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from stdr_data import contract as C
from stdr_data.cli import main as cli_main
from stdr_data.episode_columns import read_episode_table

_CANDIDATES = [Path(p) for p in filter(None, [os.environ.get("STDR_DROID_DIR")])] + [
    Path(__file__).resolve().parents[2] / "shared" / "data" / "droid",  # ../shared next to the checkout
    Path("/work/shared/data/droid"),
]
DROID = next((p for p in _CANDIDATES if (p / "index.json").exists()), _CANDIDATES[-1])
needs_droid = pytest.mark.skipif(not (DROID / "index.json").exists(),
                                 reason="DROID clips not found (set STDR_DROID_DIR); looked in "
                                        + ", ".join(map(str, _CANDIDATES)))


@pytest.fixture()
def two_clips(tmp_path) -> tuple[Path, Path]:
    folder = tmp_path / "clips"
    folder.mkdir()
    wanted = ("close_05.mp4", "pick_11.mp4")
    entries = [e for e in json.loads((DROID / "index.json").read_text()) if e["file"] in wanted]
    for e in entries:
        shutil.copy(DROID / e["file"], folder / e["file"])
    index = folder / "index.json"
    index.write_text(json.dumps(entries))
    return folder, index


@needs_droid
def test_video_folder_becomes_a_dataset(two_clips, tmp_path):
    folder, index = two_clips
    out = tmp_path / "droid"
    assert cli_main(["convert", "video", "--videos", str(folder), "--index", str(index), "--out", str(out),
                     "--size", "64", "--camera", "wrist"]) == 0
    ds = LeRobotDataset("x", root=out)
    assert ds.num_episodes == 2 and ds.fps == 30
    assert ds.meta.total_frames == 34 + 58  # every frame of both clips
    item = ds[0]
    assert item[C.image_key("wrist")].shape == (3, 64, 64)
    assert item["task"] == "Close the bottom drawer of the white file cabinet"
    table = read_episode_table(out)
    assert table["stdr/source"].tolist() == ["close_05.mp4", "pick_11.mp4"]
    assert table[C.EPISODE_KIND].tolist() == ["expert", "expert"]
    # Native size when no --size is given.
    out2 = tmp_path / "native"
    assert cli_main(["convert", "video", "--videos", str(folder), "--task", "do it", "--out", str(out2)]) == 0
    assert tuple(LeRobotDataset("y", root=out2).meta.features[C.image_key("camera")]["shape"]) == (180, 320, 3)


@needs_droid
def test_bad_videos_are_named(two_clips, tmp_path, capsys):
    folder, index = two_clips
    (folder / "broken.mp4").write_bytes(b"\x00" * 1000)
    assert cli_main(["convert", "video", "--videos", str(folder), "--task", "x", "--out", str(tmp_path / "a")]) == 2
    assert "broken.mp4: unreadable video" in capsys.readouterr().err
    (folder / "broken.mp4").unlink()
    (folder / "empty.mp4").write_bytes(b"")
    assert cli_main(["convert", "video", "--videos", str(folder), "--task", "x", "--out", str(tmp_path / "b")]) == 2
    assert "empty.mp4" in capsys.readouterr().err
    (folder / "empty.mp4").unlink()
    assert cli_main(["convert", "video", "--videos", str(folder), "--index", str(index), "--min-frames", "40",
                     "--out", str(tmp_path / "c")]) == 2
    assert "close_05.mp4: 34 frames, fewer than the 40 needed" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


@needs_droid
def test_real_video_annotated_with_changepoints(two_clips, tmp_path):
    folder, index = two_clips
    out = tmp_path / "droid"
    assert cli_main(["convert", "video", "--videos", str(folder), "--index", str(index), "--out", str(out),
                     "--size", "64"]) == 0
    assert cli_main(["annotate", str(out), "--annotator", "changepoint"]) == 2  # no task definition: K needed
    assert cli_main(["annotate", str(out), "--annotator", "changepoint", "--k", "3", "--max-frames", "16"]) == 0
    ds = LeRobotDataset("x", root=out)
    stages = np.asarray(ds.hf_dataset.with_format("numpy")[C.STAGE]).reshape(-1)
    assert set(stages) == {0, 1, 2} and C.GRASP not in ds.meta.features  # no grasp truth on real video


def test_lerobot_copy_leaves_the_original_alone(button_dataset, tmp_path):
    out = tmp_path / "copy"
    before = sorted(p.relative_to(button_dataset) for p in button_dataset.rglob("*"))
    assert cli_main(["convert", "lerobot", str(button_dataset), "--out", str(out)]) == 0
    assert cli_main(["annotate", str(out), "--annotator", "oracle"]) == 0
    assert C.STAGE in LeRobotDataset("x", root=out).meta.features
    assert C.STAGE not in LeRobotDataset("y", root=button_dataset).meta.features
    assert sorted(p.relative_to(button_dataset) for p in button_dataset.rglob("*")) == before
    meta = json.loads((out / "meta" / C.STDR_META_FILE).read_text())
    assert meta["source_dataset"] == str(button_dataset.resolve()) and meta["source_version"] == "v3.0"


def test_lerobot_copy_of_something_else(tmp_path, capsys):
    assert cli_main(["convert", "lerobot", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_contact_sheet_png(button_dataset, tmp_path):
    from viz.cli import main as viz_main

    out = tmp_path / "sheet.png"
    assert viz_main(["stages", str(button_dataset), "--episode", "1", "--png", str(out)]) == 0
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 100 and img.shape[1] > 400 and img.std() > 10
