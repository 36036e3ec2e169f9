"""The VLM annotator against a real chat-completions server on 127.0.0.1 replaying scripted answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stdr_data import contract as C
from stdr_data.annotate.apply import named_labels
from stdr_data.annotate.kselect import robust_k, trimmed_mean
from stdr_data.cli import main as cli_main
from stdr_data.episode_columns import read_episode_table

from . import vlm_server as S


def _annotate(ds, server, tmp_path, *extra: str) -> int:
    return cli_main(["annotate", str(ds), "--annotator", "vlm", "--vlm-url", server.url, "--model", "test-vlm",
                     "--cache-dir", str(tmp_path / "cache"), "--frames", "8", "--concurrency", "1",
                     "--timeout", "0.5", "--retries", "1", "--backoff", "0.01", *extra])


def _stage_frames(ds) -> dict[int, np.ndarray]:
    return named_labels(ds, None)


def test_valid_answers_become_labels_with_provenance_and_are_cached(button_copy, tmp_path, monkeypatch):
    monkeypatch.setenv("TEST_VLM_KEY", "sekret")
    with S.ScriptedVLM(default=S.valid(2)) as server:
        assert _annotate(button_copy, server, tmp_path, "--api-key-env", "TEST_VLM_KEY") == 0
        first = len(server.requests)
        assert server.headers[0]["Authorization"] == "Bearer sekret"
        assert server.requests[0]["model"] == "test-vlm"
        facts = S.request_facts(server.requests[0])
        assert len(facts["sampled"]) == 8 and facts["sampled"][0] == 0
        assert facts["sampled"][-1] == facts["num_frames"] - 1
        # A re-run is served from the cache: no request reaches the server.
        assert _annotate(button_copy, server, tmp_path) == 0
        assert len(server.requests) == first
    labels = _stage_frames(button_copy)
    table = read_episode_table(button_copy)
    for ep, row in table.iterrows():
        lab = labels[ep]
        assert len(lab) == row["length"]
        if row[C.EPISODE_KIND] == "expert":
            assert set(lab) == {0, 1} and np.all(np.diff(lab) >= 0)
            assert row["sparse_subtask_names"].tolist() == ["stage_1", "stage_2"]
            assert row["vlm_subtask_start_frames"].tolist() == row["sparse_subtask_start_frames"].tolist()
        else:
            assert not lab.any(), "negatives get stage 0"
        assert row[C.EPISODE_ANNOTATOR] == "vlm"
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    active = meta["active_labels"]
    assert active["annotator"] == "vlm" and active["model"] == "test-vlm" and active["prompt_version"] == "stdr-seg-v1"
    assert meta["stage_names"] == ["reach", "press"], "the task definition is kept"
    assert (button_copy / "meta" / C.SARM_PROPORTIONS_FILE).exists()
    # Truth is untouched and still there to compare against.
    assert set(named_labels(button_copy, "truth")[0]) == {0, 1}


def _bad(kind: str):
    def make(f):
        n, s = f["num_frames"], f["sampled"]
        mid = s[len(s) // 2]
        return {
            "prose": "Sure! Here are the stages:\n```json\n" + S.segments_json(n, s, 2) + "\n```\nHope it helps.",
            "non_monotone": json.dumps([{"stage_number": 1, "start_frame": 0, "end_frame": mid},
                                        {"stage_number": 2, "start_frame": mid - 5, "end_frame": n - 1}]),
            "gap": json.dumps([{"stage_number": 1, "start_frame": 0, "end_frame": s[1]},
                               {"stage_number": 2, "start_frame": s[4], "end_frame": n - 1}]),
            "overlap": json.dumps([{"stage_number": 1, "start_frame": 0, "end_frame": mid},
                                   {"stage_number": 2, "start_frame": mid, "end_frame": n - 1}]),
            "out_of_range": json.dumps([{"stage_number": 1, "start_frame": 0, "end_frame": mid},
                                        {"stage_number": 2, "start_frame": mid + 1, "end_frame": n + 40}]),
            "empty": "",
            "numbering": json.dumps([{"stage_number": 1, "start_frame": 0, "end_frame": mid},
                                     {"stage_number": 3, "start_frame": mid + 1, "end_frame": n - 1}]),
            "not_covering": json.dumps([{"stage_number": 1, "start_frame": 3, "end_frame": n - 1}]),
        }[kind]

    return make


@pytest.mark.parametrize(("kind", "reason"), [
    ("non_monotone", "overlap"),
    ("gap", "gap between stage 1"),
    ("overlap", "overlap"),
    ("out_of_range", "outside the episode"),
    ("empty", "empty answer"),
    ("numbering", "consecutive"),
    ("not_covering", "start at frame 0"),
])
def test_ill_formed_answers_are_requeried_with_the_reason(button_copy, tmp_path, kind, reason):
    with S.ScriptedVLM(script=[S.text(_bad(kind))], default=S.valid(2)) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 0
        # The re-query tells the model what was wrong, after its own bad answer.
        retry = next(r for r in server.requests if len(r["messages"]) > 2)
        assert reason in retry["messages"][-1]["content"]
        assert retry["messages"][-2]["role"] == "assistant"
    labels = _stage_frames(button_copy)
    assert set(labels[0]) == {0, 1}


def test_json_inside_prose_is_accepted_first_time(button_copy, tmp_path):
    with S.ScriptedVLM(default=S.text(_bad("prose"))) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 0
        assert all(len(r["messages"]) == 2 for r in server.requests), "no re-query was needed"


def test_k_is_chosen_robustly_then_other_episodes_requeried_with_k_fixed(button_copy, tmp_path):
    # Reference answers: episode 0 -> 3 stages, episode 1 -> 2 stages ... with --reference 2 the counts
    # [3, 2] tie; the trimmed mean (2.5) sits between, the smaller wins: K = 2; episode 0 is re-asked.
    script = [S.valid(3), S.valid(2)]
    with S.ScriptedVLM(script=script, default=S.valid(2)) as server:
        assert _annotate(button_copy, server, tmp_path, "--reference", "2") == 0
        fixed = [S.request_facts(r)["k"] for r in server.requests[2:]]
        assert fixed == [2]
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["k"] == 2 and meta["active_labels"]["reference_counts"] == [3, 2]


def test_wrong_k_after_the_last_try_is_reconciled(button_copy, tmp_path):
    with S.ScriptedVLM(default=S.text(lambda f: S.segments_json(f["num_frames"], f["sampled"], 3))) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2", "--max-tries", "2") == 0
        assert len(server.requests) == 4  # 2 experts x 2 tries
    meta = json.loads((button_copy / "meta" / C.STDR_META_FILE).read_text())
    assert meta["active_labels"]["reconciled"] == [0, 1]
    assert set(_stage_frames(button_copy)[0]) == {0, 1}


def test_answers_that_never_validate_fail_the_episode_and_write_nothing(button_copy, tmp_path, capsys):
    before = (button_copy / "meta" / "info.json").read_text()
    with S.ScriptedVLM(default=S.text("I cannot see any robot.")) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2", "--max-tries", "3") == 1
        assert len(server.requests) == 6  # 2 experts x 3 tries
    assert not list((tmp_path / "cache").glob("*.json")), "rejected answers are never cached"
    err = capsys.readouterr().err
    assert "episode 0: no valid segmentation after 3 tries" in err and "no labels were written" in err
    assert (button_copy / "meta" / "info.json").read_text() == before
    assert C.STAGE not in json.loads(before)["features"]


@pytest.mark.parametrize("failure", [S.status(503), S.status(500), S.hang(), S.garbage()])
def test_transport_failures_are_retried(button_copy, tmp_path, failure):
    with S.ScriptedVLM(script=[failure], default=S.valid(2), hang_seconds=1.5) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 0
    assert set(_stage_frames(button_copy)[0]) == {0, 1}


@pytest.mark.parametrize(("failure", "message"), [
    (S.status(500), "HTTP 500"), (S.hang(), "timed out"), (S.garbage(), "not a chat completion"),
])
def test_a_server_that_keeps_failing_is_a_clear_error(button_copy, tmp_path, capsys, failure, message):
    with S.ScriptedVLM(default=failure, hang_seconds=1.0) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 1
    err = capsys.readouterr().err
    assert message in err and "after 2 attempts" in err


def test_a_server_that_is_down(button_copy, tmp_path, capsys):
    with S.ScriptedVLM() as server:
        url = server.url
    rc = cli_main(["annotate", str(button_copy), "--annotator", "vlm", "--vlm-url", url, "--retries", "0",
                   "--cache-dir", str(tmp_path / "c")])
    assert rc == 1 and "unreachable" in capsys.readouterr().err


def test_a_crashed_run_resumes_from_the_cache(button_copy, tmp_path):
    # First run: episode 0 is answered, then the server breaks down for good.
    with S.ScriptedVLM(script=[S.valid(2)], default=S.status(500)) as server:
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 1
        port = server.port
    with S.ScriptedVLM(default=S.valid(2), port=port) as server:  # the same server, back up
        assert _annotate(button_copy, server, tmp_path, "--k", "2") == 0
        assert len(server.requests) == 1, "only the episode that was not answered is asked again"


def test_concurrent_requests(button_copy, tmp_path):
    with S.ScriptedVLM(default=S.valid(2)) as server:
        rc = cli_main(["annotate", str(button_copy), "--annotator", "vlm", "--vlm-url", server.url, "--k", "2",
                       "--concurrency", "4", "--cache-dir", str(tmp_path / "c"), "--frames", "6"])
        assert rc == 0 and len(server.requests) == 2


def test_too_many_frames_asked_for_names_the_episode(button_copy, tmp_path, capsys):
    with S.ScriptedVLM() as server:
        assert _annotate(button_copy, server, tmp_path, "--frames", "5000") == 1
    assert "episode 0: asked for 5000 frames but the episode has only" in capsys.readouterr().err


def test_robust_k_on_crafted_counts():
    assert robust_k([3, 3, 4, 2, 3]) == 3
    assert robust_k([2, 2, 5, 5, 9]) == 5  # tie 2 vs 5: trimmed mean 4.0 is nearer 5
    assert robust_k([4, 4, 3, 3]) == 3  # tie at equal distance: the smaller
    assert robust_k([6]) == 6
    assert trimmed_mean([1, 2, 3, 100], 0.25) == 2.5
    with pytest.raises(ValueError):
        robust_k([])
