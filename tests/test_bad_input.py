"""A careless or hostile user (issue 16): nothing they do may delete their files or hide a wrong
result. Real files, real processes, real LeRobot datasets at tiny sizes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stdr_data import contract as C
from stdr_data.cli import main as cli_main
from stdr_data.episode_columns import read_episode_table

TASK = "button-press-v3"
ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _convert_cmd(out: Path, *extra: str, episodes: int = 1) -> list[str]:
    return [sys.executable, "-m", "stdr_data.cli", "convert", "metaworld", "--task", TASK, "--episodes",
            str(episodes), "--negatives", "0", "--size", "32", "--negative-length", "10", "--out", str(out),
            "--no-progress", *extra]


def _wait_for(cond, proc: subprocess.Popen, what: str, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"never saw {what} (process exited {proc.poll()})")


def write_clip(path: Path, frames: int = 6, size: tuple[int, int] = (48, 64), fps: int = 10, seed: int = 0) -> Path:
    """A tiny real H.264 clip (PyAV), for the video source."""
    import av

    rng = np.random.default_rng(seed)
    h, w = size
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for _ in range(frames):
            img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            c.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        c.mux(s.encode())
    return path


@pytest.fixture()
def clips(tmp_path) -> Path:
    folder = tmp_path / "clips"
    folder.mkdir()
    for i in range(2):
        write_clip(folder / f"clip_{i}.mp4", seed=i)
    return folder


def _video(folder: Path, out: Path, *extra: str) -> int:
    return cli_main(["convert", "video", "--videos", str(folder), "--out", str(out), *extra])


# -- 1. --overwrite replaces only what this toolkit made --------------------------------------------
def test_overwrite_refuses_a_folder_it_did_not_make(tmp_path, capsys, clips):
    p = tmp_path / "p"
    p.mkdir()
    (p / "thesis.txt").write_text("four years")
    assert cli_main(["convert", "metaworld", "--task", TASK, "--episodes", "1", "--negatives", "0", "--size", "32",
                     "--out", str(p), "--overwrite", "--no-progress", "--inline-writer"]) == 2
    err = capsys.readouterr().err
    assert "not a dataset made by stdr" in err and str(p) in err
    assert (p / "thesis.txt").read_text() == "four years"
    # without --overwrite the refusal does not suggest it
    assert cli_main(["convert", "metaworld", "--task", TASK, "--out", str(p), "--no-progress"]) == 2
    assert "--overwrite" not in capsys.readouterr().err.split("error:")[1]

    # the input of the same command is never replaced, even when asked to
    before = sorted(x.name for x in clips.iterdir())
    assert _video(clips, clips, "--task", "t", "--overwrite") == 2
    assert "input" in capsys.readouterr().err
    assert sorted(x.name for x in clips.iterdir()) == before
    assert _video(clips, clips.parent, "--task", "t", "--overwrite") == 2  # a folder holding the input
    assert sorted(x.name for x in clips.iterdir()) == before

    # a dataset stdr made is replaced when asked
    out = tmp_path / "ds"
    assert _video(clips, out, "--task", "t") == 0
    assert _video(clips, out, "--task", "t", "--overwrite", "--size", "32") == 0
    assert json.loads((out / "meta" / "info.json").read_text())["features"][C.image_key("camera")]["shape"][:2] \
        == [32, 32]


# -- 2. one run per output ---------------------------------------------------------------------------
def test_a_second_run_on_the_same_output_is_refused_while_the_first_runs(tmp_path, capsys):
    out = tmp_path / "ds"
    lock = tmp_path / ".ds.lock"
    first = subprocess.Popen(_convert_cmd(out), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: lock.exists() and lock.read_text().strip() == str(first.pid), first, "the first run's lock")
        for extra in ([], ["--overwrite"], ["--resume"]):  # the second run: this process
            assert cli_main(_convert_cmd(out, *extra)[3:]) == 2
            err = capsys.readouterr().err
            assert f"in use by PID {first.pid}" in err, err
            assert first.poll() is None, "the first run ended before the second was refused: the test proves nothing"
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err
    assert len(read_episode_table(out)) == 1
    assert not lock.exists(), "a finished run removes its lock file"


def test_a_staging_folder_without_a_plan_gets_one_clear_advice(tmp_path, capsys):
    out = tmp_path / "ds"
    (tmp_path / ".ds.partial").mkdir()
    assert cli_main(["convert", "metaworld", "--task", TASK, "--size", "32", "--out", str(out), "--resume",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no plan.json" in err and "--overwrite" in err and "other settings" not in err


def test_resume_into_a_folder_of_other_files_is_refused(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert cli_main(["convert", "metaworld", "--task", TASK, "--size", "32", "--out", str(out), "--resume",
                     "--no-progress"]) == 2
    assert "not a dataset made by stdr" in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "mine"


# -- 11. the background writer dies with its parent; 2. its stale lock is taken over ---------------------
def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _is_writer(pid: int) -> bool:
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def test_kill_9_of_a_conversion_takes_its_writer_along_and_resume_takes_over_the_lock(tmp_path):
    out = tmp_path / "ds"
    proc = subprocess.Popen(_convert_cmd(out, episodes=3), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: any(_is_writer(c) for c in _children(proc.pid)), proc, "the background writer")
        writers = [c for c in _children(proc.pid) if _is_writer(c)]
        os.kill(proc.pid, signal.SIGKILL)  # what the OOM killer sends: no handler runs
        proc.wait(timeout=30)
        deadline = time.time() + 60
        while time.time() < deadline and any(_alive(w) for w in writers):
            time.sleep(0.1)
        assert not any(_alive(w) for w in writers), "the writer outlived its parent"
    finally:
        if proc.poll() is None:
            proc.kill()
    lock = tmp_path / ".ds.lock"
    assert lock.exists() and lock.read_text().strip() == str(proc.pid), "a stale lock is left, as after a crash"
    assert cli_main(_convert_cmd(out, "--resume", episodes=3)[3:]) == 0
    assert len(read_episode_table(out)) == 3
    assert not lock.exists()


# -- 7, 8, 9, index problems: the video source ---------------------------------------------------------
def _index(folder: Path, entries) -> Path:
    path = folder / "index.json"
    path.write_text(entries if isinstance(entries, str) else json.dumps(entries))
    return path


def test_index_paths_may_not_leave_the_videos_folder(tmp_path, clips, capsys):
    outside = tmp_path / "outside"
    outside.mkdir()
    write_clip(outside / "secret.mp4", seed=5)
    out = tmp_path / "ds"
    for file in ("../outside/secret.mp4", str(outside / "secret.mp4")):
        index = _index(clips, [{"file": "clip_0.mp4", "instruction": "a"}, {"file": file, "instruction": "b"}])
        assert _video(clips, out, "--index", str(index)) == 2
        err = capsys.readouterr().err
        assert "outside --videos" in err and file in err and "--allow-outside-videos" in err
        assert not out.exists()
    index = _index(clips, [{"file": "clip_0.mp4", "instruction": "a"},
                           {"file": "../outside/secret.mp4", "instruction": "b"}])
    assert _video(clips, out, "--index", str(index), "--allow-outside-videos") == 0
    table = read_episode_table(out)
    assert table["stdr/source"].tolist() == ["clip_0.mp4", "../outside/secret.mp4"], "provenance as given"
    meta = json.loads((out / "meta" / C.STDR_META_FILE).read_text())
    assert [c["file"] for c in meta["clips"]] == ["clip_0.mp4", "../outside/secret.mp4"]


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        ([{"file": "clip_0.mp4", "instruction": 123}], "entry 0"),
        ([{"file": "clip_0.mp4", "instruction": "a"}, {"file": "clip_1.mp4", "instruction": None}], "entry 1"),
        ([{"file": 7, "instruction": "a"}], "'file' must be a non-empty string"),
        (["clip_0.mp4"], "entry 0 is a str"),
        ({"file": "clip_0.mp4"}, "got a dict"),
        ([], "lists no clips"),
        ("[{'file': ", "is not JSON"),
        ([{"file": "clip_0.mp4", "instruction": "a"}, {"file": "./clip_0.mp4", "instruction": "b"}], "listed twice"),
    ],
)
def test_bad_index_is_one_clear_error_before_staging(tmp_path, clips, capsys, entries, message):
    index = _index(clips, entries)
    out = tmp_path / "ds"
    assert _video(clips, out, "--index", str(index)) == 2
    err = capsys.readouterr().err
    assert message in err and str(index) in err and "Traceback" not in err
    assert not out.exists() and not (tmp_path / ".ds.partial").exists()


def test_clips_left_out_of_the_index_are_reported(tmp_path, clips, caplog):
    index = _index(clips, [{"file": "clip_0.mp4", "instruction": "a"}])
    with caplog.at_level("WARNING"):
        assert _video(clips, tmp_path / "ds", "--index", str(index)) == 0
    assert "clip_1.mp4" in caplog.text and "not in the index" in caplog.text


@pytest.mark.parametrize("size", ["0", "-5", "4096"])
def test_video_size_is_checked_like_the_simulators(tmp_path, clips, capsys, size):
    out = tmp_path / "ds"
    assert _video(clips, out, "--task", "t", "--size", size) == 2
    err = capsys.readouterr().err
    assert "--size" in err and "[16, 1024]" in err
    assert not out.exists() and not (tmp_path / ".ds.partial").exists()


def test_video_upscaling_is_announced(tmp_path, clips, caplog):
    with caplog.at_level("WARNING"):
        assert _video(clips, tmp_path / "ds", "--task", "t", "--size", "96") == 0
    assert "upscales 2 clip(s)" in caplog.text


def test_a_clip_that_breaks_mid_write_leaves_no_staging(tmp_path, clips, capsys, monkeypatch):
    from stdr_data.sources import video

    real = video.decode

    def truncated(path, size=None):
        if path.name == "clip_1.mp4":
            raise ValueError(f"{path}: unreadable video (truncated)")
        return real(path, size)

    monkeypatch.setattr(video, "decode", truncated)
    out = tmp_path / "ds"
    assert _video(clips, out, "--task", "t") == 2
    assert "clip_1.mp4" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / ".ds.partial").exists()
    monkeypatch.setattr(video, "decode", real)
    assert _video(clips, out, "--task", "t") == 0  # nothing blocks the next run


# -- 3. the VLM answer cache keeps only answers that validated -------------------------------------------
def _vlm(ds, server, cache, *extra: str) -> int:
    return cli_main(["annotate", str(ds), "--annotator", "vlm", "--vlm-url", server.url, "--model", "test-vlm",
                     "--cache-dir", str(cache), "--frames", "6", "--concurrency", "1", "--k", "2", "--max-tries", "2",
                     "--timeout", "2", "--retries", "0", *extra])


def test_bad_answers_are_not_replayed_after_the_server_is_fixed(button_copy, tmp_path, capsys, caplog):
    from . import vlm_server as S

    cache = tmp_path / "cache"
    with S.ScriptedVLM(default=S.text("[]")) as broken:
        with caplog.at_level("WARNING"):
            assert _vlm(button_copy, broken, cache) == 1
        port = broken.port
    assert "not cached" in caplog.text, "the rejects stay in the log"
    assert not list(cache.glob("*.json"))
    with S.ScriptedVLM(default=S.valid(2), port=port) as fixed:  # the same URL, now answering well
        assert _vlm(button_copy, fixed, cache) == 0
        assert len(fixed.requests) == 2, "every expert is asked again"
        assert _vlm(button_copy, fixed, cache) == 0
        assert len(fixed.requests) == 2, "the valid answers are cached"
        assert _vlm(button_copy, fixed, cache, "--refresh-cache") == 0
        assert len(fixed.requests) == 4, "--refresh-cache asks again"
    with S.ScriptedVLM(default=S.valid(2)) as other:  # the same model name on another server
        assert _vlm(button_copy, other, cache) == 0
        assert len(other.requests) == 2, "the server is part of the key"
        before = sorted(cache.iterdir())
        assert _vlm(button_copy, other, tmp_path / "unused", "--no-cache") == 0
        assert len(other.requests) == 4 and not (tmp_path / "unused").exists()
        assert sorted(cache.iterdir()) == before


# -- 4, 5. one meaning of --labels ---------------------------------------------------------------------
def test_labels_resolve_to_one_annotation_in_the_config_and_the_data(button_copy, tmp_path):
    from recipes.train_reward import Args, build_config
    from stdr_data.annotate.apply import named_labels, write_labels
    from stdr_models.features import load_episodes

    truth = named_labels(button_copy, "truth")
    assert cli_main(["annotate", str(button_copy), "--annotator", "oracle"]) == 0
    # then a coarser annotation with another K becomes the active one
    coarse = {e: np.minimum(np.arange(len(lab)) * 3 // len(lab), 2) for e, lab in truth.items()}
    write_labels(button_copy, coarse, name="coarse", stage_names=["a", "b", "c"], info={"annotator": "test"})
    cache = tmp_path / "features"
    for labels, names, source, expected in (("oracle", ["reach", "press"], "oracle", truth),
                                            ("truth", ["reach", "press"], "truth", truth),
                                            ("active", ["a", "b", "c"], "test", coarse),
                                            ("coarse", ["a", "b", "c"], "test", coarse)):
        cfg, camera, size = build_config(Args(dataset=button_copy, labels=labels, window=4), "cpu")
        assert cfg.stage_names == names and cfg.label_source == source, labels
        eps = load_episodes(button_copy, encoder=cfg.encoder, pretrained=True, image_size=size, camera=camera,
                            labels=labels, cache_dir=cache, progress=False)
        for e in eps:
            if e.kind == "expert" or expected is coarse:
                np.testing.assert_array_equal(e.stage, expected[e.episode], err_msg=labels)
    with pytest.raises(ValueError, match=r"--labels 'changepoint'.*expected active, truth or one of: oracle, coarse"):
        build_config(Args(dataset=button_copy, labels="changepoint"), "cpu")


def test_labels_truth_on_a_video_dataset_is_a_clear_error(tmp_path, clips, capsys):
    from recipes import train_reward
    from stdr_data.dataclass_cli import run_main

    out = tmp_path / "ds"
    assert _video(clips, out, "--task", "t", "--size", "32") == 0
    rc = run_main(train_reward.main, ["--dataset", str(out), "--labels", "truth", "--out", str(tmp_path / "ck")])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("train_reward: error: --labels truth") or "error: --labels truth" in last, last
    assert "not made by a simulator" in last and str(out) in last
    assert not (tmp_path / "ck").exists()


# -- 6. online success and env ids ---------------------------------------------------------------------
def test_online_success_is_checked_not_broadcast(tiny_model):
    import torch

    from stdr_models.online import STDRReward

    path, eps, _, _ = tiny_model
    feats = np.stack([eps[0].feats["plain"][5], eps[-1].feats["plain"][0]]).astype(np.float32)

    def fresh() -> STDRReward:
        r = STDRReward.from_pretrained(path, device="cpu", num_envs=2)
        r.reset()
        return r

    plain = fresh().score_features(feats)
    assert (plain < 1).all(), "these frames must not already score 1.0 for the test to mean anything"
    for good in ([True, False], np.array([1, 0]), torch.tensor([True, False]), np.array([1.0, 0.0])):
        r = fresh().score_features(feats, good)
        assert r[0] == 1.0 and r[1] == pytest.approx(plain[1]), good
    reward = fresh()
    for bad, message in (([True], r"shape \(2,\)"), ([np.nan, 0.0], "exactly 0/1"), ([0.5, 0.0], "exactly 0/1"),
                         (np.ones((2, 1), bool), r"shape \(2,\)"), (["yes", "no"], "dtype")):
        with pytest.raises(ValueError, match=message):
            reward.score_features(feats, bad)
    np.testing.assert_array_equal(reward.score_features(feats), plain)  # a refused call changed nothing
    for bad in ([-1], [0.5], [True, False], [2], [[0]]):
        with pytest.raises(ValueError, match="env_ids"):
            reward.reset(bad)
    reward.reset(torch.tensor([1]))
    reward.reset(np.array([0, 1]))
    with pytest.raises(ValueError, match="frames"):
        reward([[0]], None)


# -- 10 and checkpoint errors: train_ppo validates before it writes --------------------------------------
def _bad_checkpoints(tmp_path: Path, tiny: Path) -> dict[str, tuple[Path, str]]:
    import shutil

    cases = {}
    for name, edit in (("truncated", "weights"), ("other", "type"), ("sarm", "type"), ("notjson", "json"),
                       ("empty", "empty")):
        ck = tmp_path / f"ck_{name}"
        if edit == "empty":
            ck.mkdir()
            cases[name] = (ck, "no config.json")
            continue
        shutil.copytree(tiny, ck)
        if edit == "weights":
            data = (ck / "model.safetensors").read_bytes()
            (ck / "model.safetensors").write_bytes(data[: len(data) // 3])
            cases[name] = (ck, "model.safetensors is unreadable")
        elif edit == "type":
            cfg = json.loads((ck / "config.json").read_text())
            (ck / "config.json").write_text(json.dumps({**cfg, "type": name}))
            cases[name] = (ck, f"\"type\": '{name}'")
        else:
            (ck / "config.json").write_text("{not json")
            cases[name] = (ck, "not a JSON object")
    return cases


def test_bad_checkpoints_are_named_as_such(tiny_model, tmp_path):
    from stdr_models.online import STDRReward

    for ck, message in _bad_checkpoints(tmp_path, tiny_model[0]).values():
        with pytest.raises(ValueError, match="is not an STDR checkpoint") as e:
            STDRReward.from_pretrained(ck, device="cpu")
        assert str(ck) in str(e.value) and message in str(e.value), str(e.value)


def test_train_ppo_writes_nothing_before_its_input_is_valid(tiny_model, tmp_path, capsys):
    from recipes import train_ppo
    from stdr_data.dataclass_cli import run_main

    runs = tmp_path / "runs"
    base = ["--out", str(runs), "--total-steps", "8", "--n-envs", "1", "--vec", "dummy", "--no-progress"]
    ck = _bad_checkpoints(tmp_path, tiny_model[0])["truncated"][0]
    for argv, message in (
        (["--task", "button-pres-v3", "--reward", "sparse"], "button-press-v3"),
        (["--task", TASK, "--reward", "stdr", "--reward-checkpoint", str(ck)], "is not an STDR checkpoint"),
        (["--task", TASK, "--reward", "stdr", "--reward-checkpoint", str(tmp_path / "nothing")], "no config.json"),
    ):
        assert run_main(train_ppo.main, [*argv, *base]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not runs.exists(), f"{argv} left {sorted(runs.rglob('*'))}"
    assert run_main(train_ppo.main, ["--run-dir", str(runs / "x"), "--resume"]) == 2
    assert "holds no run" in capsys.readouterr().err

    # --overwrite replaces a run folder, never a folder of other files
    mine = runs / TASK / "sparse" / "seed0"
    mine.mkdir(parents=True)
    (mine / "notes.txt").write_text("mine")
    assert run_main(train_ppo.main, ["--task", TASK, "--reward", "sparse", "--overwrite", *base]) == 2
    assert "not a run folder made by train_ppo" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "mine"


# -- weak messages: out-of-range values, two annotations at once, a checkpoint for another task ------------
@pytest.mark.parametrize(("flags", "message"), [(["--k", "0"], "--k must be >= 1"),
                                                (["--frames", "0"], "--frames must be >= 1")])
def test_annotate_out_of_range_values_are_errors(button_copy, capsys, flags, message):
    assert cli_main(["annotate", str(button_copy), "--annotator", "changepoint", *flags]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(("flags", "message"), [
    (["--epochs", "0"], "--epochs must be >= 1"), (["--epochs", "-3"], "--epochs must be >= 1"),
    (["--steps", "0"], "--steps must be >= 1"), (["--image-size", "0"], "--image-size must be in [16, 1024]"),
])
def test_train_reward_out_of_range_values_are_errors(button_dataset, tmp_path, capsys, flags, message):
    from recipes import train_reward
    from stdr_data.dataclass_cli import run_main

    assert run_main(train_reward.main, ["--dataset", str(button_dataset), "--labels", "truth",
                                        "--out", str(tmp_path / "ck"), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "ck").exists()


def test_two_annotations_at_once_are_refused_with_the_pid(button_copy, capsys):
    code = (f"import time\nfrom stdr_data.writer import OutputLock\nlock = OutputLock({str(button_copy)!r})\n"
            "print('held', flush=True)\ntime.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", code], env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = (button_copy / "meta" / "info.json").read_text()
        assert cli_main(["annotate", str(button_copy), "--annotator", "oracle"]) == 2
        assert f"in use by PID {holder.pid}" in capsys.readouterr().err
        assert (button_copy / "meta" / "info.json").read_text() == before
    finally:
        holder.kill()
        holder.wait()
    assert cli_main(["annotate", str(button_copy), "--annotator", "oracle"]) == 0  # the dead holder's lock is free


def test_eval_reward_figures_and_a_checkpoint_for_another_task(tiny_model, button_dataset, pick_place_dataset,
                                                               tmp_path, capsys):
    import torch

    from recipes import eval_reward
    from stdr_models.features import windows
    from stdr_models.online import STDRReward

    path, _, _, cache = tiny_model
    report = eval_reward.main(["--checkpoint", str(path), "--dataset", str(button_dataset), "--device", "cpu",
                               "--out", str(tmp_path / "a"), "--cache-dir", str(cache)])
    err = capsys.readouterr().err
    assert "WARNING: the checkpoint has K=4" in err and "K=2" in err and report["warnings"]
    # on its own training data: said so, and the figures are the model's own scores
    report = eval_reward.main(["--checkpoint", str(path), "--dataset", str(pick_place_dataset), "--device", "cpu",
                               "--out", str(tmp_path / "b"), "--cache-dir", str(cache)])
    assert "the dataset the checkpoint was trained on" in capsys.readouterr().err
    model = STDRReward.from_pretrained(path, device="cpu").model
    _, eps, _, _ = tiny_model
    with torch.no_grad():
        means = {e.episode: float(model.score(torch.from_numpy(windows(e.feats["plain"], model.config.window)))
                                  .reward.mean()) for e in eps}
    experts = [means[e.episode] for e in eps if e.kind == "expert"]
    others = [means[e.episode] for e in eps if e.kind != "expert"]
    assert report["mean_reward_expert"] == pytest.approx(np.mean(experts), abs=1e-6)
    assert report["mean_reward_negative"] == pytest.approx(np.mean(others), abs=1e-6)
    assert report["auroc_expert_vs_negative"] == pytest.approx(eval_reward.auroc(experts, others))
    assert (tmp_path / "b" / "report.json").exists() and (tmp_path / "b" / "reward_curves.png").stat().st_size > 0


def test_a_checkpoint_for_another_task_is_flagged_for_train_ppo(tiny_model):
    from recipes.train_ppo import task_fit_warning
    from stdr_models.modeling_stdr import load_config

    cfg = load_config(tiny_model[0])  # pick-place stages, truth labels
    assert task_fit_warning("metaworld", "pick-place-v3", cfg) is None
    assert "another task" in task_fit_warning("metaworld", TASK, cfg)


# -- untested paths: the Mahalanobis fusion's arithmetic ---------------------------------------------------
def test_fusion_follows_its_definition(tiny_model):
    """p = g * p_reg + (1 - g) * nearest_progress with g = sigmoid(-kappa d), and p = 0 past eta."""
    import dataclasses

    import torch

    from stdr_models.features import windows
    from stdr_models.online import STDRReward

    path, eps, _, _ = tiny_model
    model = STDRReward.from_pretrained(path, device="cpu").model
    w = torch.from_numpy(np.concatenate([windows(e.feats["plain"], model.config.window) for e in eps]))
    base = model.config

    def run(**kw):
        model.config = dataclasses.replace(base, **kw)
        with torch.no_grad():
            return model.score(w)

    try:
        trusted = run(kappa=0.0, eta=1e9)  # g = 1/2 everywhere
        nearest = run(kappa=1e9, eta=1e9)  # g = 0 wherever d > 0: the retrieved progress alone
        d = trusted.distance
        assert (d > 0).any() and torch.equal(trusted.stage, nearest.stage)
        on = d > 0
        torch.testing.assert_close(trusted.progress[on], 0.5 * trusted.progress_reg[on] + 0.5 * nearest.progress[on])
        assert not torch.allclose(trusted.progress[on], trusted.progress_reg[on]), "retrieval must matter here"
        cut = float(d.median())
        gated = run(kappa=0.0, eta=cut)
        assert (gated.progress[d > cut] == 0).all()
        assert torch.equal(gated.progress[d <= cut], trusted.progress[d <= cut])
        k = float(model.k_eff)
        torch.testing.assert_close(gated.reward[d > cut], (gated.stage[d > cut].float() / k).clamp(0, 1))
        plain = run(use_ood_gates=False)
        torch.testing.assert_close(plain.progress, plain.progress_reg)
    finally:
        model.config = base


def test_a_lerobot_copy_never_replaces_or_nests_in_its_source(button_dataset, tmp_path, capsys):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(button_dataset, src)
    before = sorted(str(p.relative_to(src)) for p in src.rglob("*"))
    for out, message in ((src, "is an input"), (src / "copy", "inside the dataset"), (tmp_path, "holding the input")):
        assert cli_main(["convert", "lerobot", str(src), "--out", str(out), "--overwrite"]) == 2
        assert message in capsys.readouterr().err
    assert sorted(str(p.relative_to(src)) for p in src.rglob("*")) == before
