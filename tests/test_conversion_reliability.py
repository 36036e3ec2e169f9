"""Atomic, resumable conversion and clear errors for bad input (real MetaWorld, tiny sizes)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from stdr_data import contract as C
from stdr_data.cli import main as cli_main
from stdr_data.convert import convert_metaworld
from stdr_data.episode_columns import read_episode_table
from stdr_data.sources import metaworld as mw
from stdr_data.writer import OutputExistsError

TASK = "button-press-v3"
SMALL = dict(size=32, negative_length=10)


def _cfg(**kw):
    return mw.MetaWorldConfig(TASK, **{**SMALL, **kw})


def _staging(out):
    return out.parent / f".{out.name}.partial"


def test_interrupted_run_leaves_no_dataset_and_resume_finishes_without_duplicates(tmp_path, monkeypatch):
    out = tmp_path / "ds"
    real = mw.MetaWorldSource.expert_episode
    calls = []

    def flaky(self, base_seed, slot):
        calls.append(slot)
        if slot == 2:
            raise KeyboardInterrupt  # as if Ctrl-C arrived while simulating the third episode
        return real(self, base_seed, slot)

    monkeypatch.setattr(mw.MetaWorldSource, "expert_episode", flaky)
    with pytest.raises(KeyboardInterrupt):
        convert_metaworld(_cfg(), out, episodes=3, negatives=1, progress=False, background_writer=False)
    assert not out.exists(), "an interrupted conversion must not leave a dataset at the output path"
    assert sorted(p.stem for p in (_staging(out) / "episodes").glob("*.json")) == ["expert_0000", "expert_0001"]

    with pytest.raises(OutputExistsError, match="--resume"):
        convert_metaworld(_cfg(), out, episodes=3, negatives=1, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        convert_metaworld(_cfg(), out, episodes=4, negatives=1, progress=False, resume=True)

    monkeypatch.setattr(mw.MetaWorldSource, "expert_episode", real)
    calls.clear()
    convert_metaworld(_cfg(), out, episodes=3, negatives=1, progress=False, resume=True)
    assert not _staging(out).exists()
    ds = LeRobotDataset("stdr/test", root=out)
    table = read_episode_table(out)
    assert ds.num_episodes == 4 and table[C.EPISODE_KIND].tolist() == ["expert"] * 3 + ["random"]
    assert table[C.EPISODE_SEED].nunique() == 4

    # The resumed dataset equals an uninterrupted one (episodes depend only on their own seeds).
    ref = convert_metaworld(_cfg(), tmp_path / "ref", episodes=3, negatives=1, progress=False)
    ref_table = read_episode_table(ref)
    assert table[C.EPISODE_SEED].tolist() == ref_table[C.EPISODE_SEED].tolist()
    assert table["length"].tolist() == ref_table["length"].tolist()
    a = LeRobotDataset("a", root=out).hf_dataset.with_format("numpy")[C.STATE]
    b = LeRobotDataset("b", root=ref).hf_dataset.with_format("numpy")[C.STATE]
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    # --resume on the complete dataset is a no-op; without --overwrite it is refused.
    convert_metaworld(_cfg(), out, episodes=3, negatives=1, progress=False, resume=True)
    with pytest.raises(OutputExistsError, match="--overwrite"):
        convert_metaworld(_cfg(), out, episodes=3, negatives=1, progress=False)


def test_overwrite_replaces_only_when_done(tmp_path):
    out = tmp_path / "ds"
    convert_metaworld(_cfg(), out, episodes=1, negatives=0, progress=False, background_writer=False)
    convert_metaworld(_cfg(), out, episodes=2, negatives=1, progress=False, overwrite=True,
                      background_writer=False)
    assert LeRobotDataset("x", root=out).num_episodes == 3
    assert not any(p.name.startswith(".ds") for p in tmp_path.iterdir())


def test_ctrl_c_on_the_cli_keeps_finished_episodes(tmp_path):
    """Ctrl-C as a terminal sends it (SIGINT to the whole process group, background writer included):
    exit 130, no dataset at the output path, and --resume completes it."""
    out = tmp_path / "ds"
    # 8 episodes: Ctrl-C comes after the second, leaving a window of six even on a crowded machine
    args = [sys.executable, "-m", "stdr_data.cli", "convert", "metaworld", "--task", TASK, "--episodes", "8",
            "--negatives", "0", "--size", "32", "--out", str(out), "--no-progress"]
    # SIGINT back to its default in the child: a shell's background jobs (`cmd &`, as CI runners may
    # launch the suite) inherit SIGINT ignored, and a Python started that way never sees Ctrl-C.
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    journal = _staging(out) / "episodes"
    deadline = time.time() + 120
    while time.time() < deadline and not list(journal.glob("expert_0001.json")) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the conversion finished before Ctrl-C could be sent"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "--resume" in err and not out.exists()
    assert cli_main(["convert", "metaworld", "--task", TASK, "--episodes", "8", "--negatives", "0",
                     "--size", "32", "--out", str(out), "--no-progress", "--resume"]) == 0
    assert LeRobotDataset("x", root=out).num_episodes == 8


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--task", "pick-plase-v3"], "Did you mean pick-place-v3"),
        (["--task", "not-a-task"], "Valid tasks: assembly-v3"),
        (["--size", "7"], "image size must be an integer in [16, 1024]"),
        (["--size", "5000"], "image size must be an integer in [16, 1024]"),
        (["--camera", "nocam"], "unknown camera(s) ['nocam']"),
        (["--camera", "corner,behindGripper,nocam"], "available: topview, corner"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--negatives", "-1"], "--negatives must be >= 0"),
        (["--horizon", "900"], "horizon must be in [1, 500]"),
    ],
)
def test_bad_input_is_a_clear_error_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "ds"
    base = {"--task": TASK, "--out": str(out)}
    given = dict(zip(argv[::2], argv[1::2], strict=True))
    args = ["convert", "metaworld", *[x for k, v in {**base, **given}.items() for x in (k, v)], "--no-progress"]
    assert cli_main(args) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not _staging(out).exists()


def test_existing_output_is_refused(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    assert cli_main(["convert", "metaworld", "--task", TASK, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "not a dataset made by stdr" in err and "--overwrite" not in err, "never suggest deleting someone's files"
    assert (out / "precious.txt").read_text() == "keep me"


def test_info_on_something_that_is_not_a_dataset(tmp_path, capsys):
    assert cli_main(["info", str(tmp_path)]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_expert_failures_are_retried_and_counted(tmp_path, monkeypatch):
    real = mw.MetaWorldSource.rollout
    failed = set()

    def sometimes_fail(self, kind, seed, render=True):
        ep = real(self, kind, seed, render)
        if kind == "expert" and len(failed) < 2 and seed not in failed:
            failed.add(seed)
            ep.success = [False] * len(ep)  # as if the expert had missed
        return ep

    monkeypatch.setattr(mw.MetaWorldSource, "rollout", sometimes_fail)
    out = convert_metaworld(_cfg(), tmp_path / "ds", episodes=2, negatives=0, progress=False,
                            background_writer=False)
    table = read_episode_table(out)
    assert table[C.EPISODE_SUCCESS].all()
    assert int(table[C.EPISODE_RETRIES].sum()) == 2
    assert not set(table[C.EPISODE_SEED]) & failed, "a failed attempt is never saved as an expert"
    from stdr_data.info import dataset_summary

    s = dataset_summary(out)
    assert s["expert_attempts"] == 4 and s["expert_retries"] == 2 and s["expert_success_rate"] == 0.5


def test_mujoco_gl_defaults_to_egl():
    assert os.environ["MUJOCO_GL"] == "egl"
