"""The Rerun stage view writes a recording that Rerun reads back with the episode's stages."""

from __future__ import annotations

from viz.cli import main as viz_main


def _series(path, entity: str) -> list[tuple[int, float]]:
    from rerun.experimental import RrdReader

    rows = []
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            frames = batch.column(batch.schema.names.index("frame")).to_pylist()
            values = batch.column(batch.schema.names.index("Scalars:scalars")).to_pylist()
            rows += [(f, v[0]) for f, v in zip(frames, values, strict=True)]
    return sorted(rows)


def test_stages_rrd_written_and_readable(button_dataset, tmp_path):
    from stdr_data.episode_columns import read_episode_table

    out = tmp_path / "ep0.rrd"
    assert viz_main(["stages", str(button_dataset), "--episode", "0", "--save", str(out)]) == 0
    rows = _series(out, "/stage/truth.stage_index")
    row = read_episode_table(button_dataset).loc[0]
    assert len(rows) == int(row["length"])
    press_start = int(row["truth_subtask_start_frames"][1])
    assert [v for _, v in rows] == [0.0] * press_start + [1.0] * (len(rows) - press_start)


def test_stages_unknown_episode(button_dataset, capsys, tmp_path):
    assert viz_main(["stages", str(button_dataset), "--episode", "99", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "no episode 99" in capsys.readouterr().err


def test_rewards_rrd(tiny_model, pick_place_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("STDR_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "rewards.rrd"
    assert viz_main(["rewards", str(pick_place_dataset), "--checkpoint", str(tiny_model[0]), "--episode", "1",
                     "--save", str(out), "--device", "cpu"]) == 0
    reward = [v for _, v in _series(out, "/reward/reward")]
    truth = [v for _, v in _series(out, "/stage/truth")]
    assert len(reward) == len(truth) > 10 and all(0.0 <= r <= 1.0 for r in reward)
