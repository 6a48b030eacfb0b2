"""TensorBoard mirror of the trainings' JSONL logs: events readable back with the logged tags
and steps, rank gating, resumed runs without duplicated steps, conversion of old runs."""

from __future__ import annotations

import json
import math
import time

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from hnr_taichi.runlog import (
    SCHEMAS,
    TensorBoardLog,
    clean_records,
    detect_schema,
    jsonl_to_tensorboard,
    log_series,
    read_log,
    record_scalars,
)


def _scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _hnr_record(step: int, total: float) -> dict:
    return {
        "step": step,
        "total": total,
        "view": total / 2,
        "view_cos": 0.5,
        "views_per_s": 4.0,
        "lr": 1e-4,
        "grad": math.nan,  # not finite: left out
        "elapsed_s": 2.0 * step,
        "rank": 0,
    }


def test_records_become_grouped_tags():
    tags = record_scalars(_hnr_record(3, 1.0), SCHEMAS["hnr"])
    assert tags == {
        "loss/total": 1.0,
        "loss/view": 0.5,
        "train/view_cos": 0.5,
        "throughput/views_per_s": 4.0,
        "optim/lr": 1e-4,
    }
    assert record_scalars({"iteration": 1, "loss": 2.0, "new": 1}, SCHEMAS["policy"]) == {
        "loss/imitation": 2.0,
        "other/new": 1.0,
    }


def test_events_read_back_with_tags_and_steps(tmp_path):
    with TensorBoardLog(tmp_path / "tb", SCHEMAS["hnr"], purge_step=1) as tb:
        for s in (10, 20, 30):
            tb.write(_hnr_record(s, 1.0 / s))
        tb.write({"event": "resume", "step": 30})  # events are not scalars
        tb.scalars(30, {"eval/score": 0.25})
    got = _scalars(tmp_path / "tb")
    assert set(got) == {
        "loss/total",
        "loss/view",
        "train/view_cos",
        "throughput/views_per_s",
        "optim/lr",
        "eval/score",
    }
    assert [s for s, _ in got["loss/total"]] == [10, 20, 30]
    assert got["loss/total"][1][1] == pytest.approx(0.05)
    assert got["eval/score"] == [(30, 0.25)]


def test_other_ranks_write_nothing(tmp_path):
    tb = TensorBoardLog(tmp_path / "tb", SCHEMAS["hnr"], enabled=False)
    tb.write(_hnr_record(1, 1.0))
    tb.close()
    assert not tb.enabled and not (tmp_path / "tb").exists()


def test_resume_hides_what_a_killed_session_logged_past_its_checkpoint(tmp_path):
    d = tmp_path / "tb"
    first = TensorBoardLog(d, SCHEMAS["hnr"], purge_step=1)
    for s in range(1, 6):  # killed after step 5, its checkpoint at step 3
        first.write(_hnr_record(s, 1.0))
    first.close()
    time.sleep(1.05)  # event files are named by the second they were opened
    resumed = TensorBoardLog(d, SCHEMAS["hnr"], purge_step=4)
    for s in range(4, 8):
        resumed.write(_hnr_record(s, 2.0))
    resumed.close()
    got = _scalars(d)["loss/total"]
    assert [s for s, _ in got] == [1, 2, 3, 4, 5, 6, 7]  # each step once
    assert [v for _, v in got] == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0]  # the resumed values


def test_clean_records_keeps_the_last_session():
    rows = [
        {"step": 1, "loss": 3.0},
        {"step": 2, "loss": 2.0},
        {"step": 3, "loss": 1.5},
        {"event": "resume", "step": 2},
        {"step": 3, "loss": 1.0},
        {"step": 4, "loss": 0.5},
    ]
    kept, resumes = clean_records(rows, SCHEMAS["clip"])
    assert [(r["step"], r["loss"]) for r in kept] == [(1, 3.0), (2, 2.0), (3, 1.0), (4, 0.5)]
    assert resumes == [2]
    steps, values = log_series(kept, SCHEMAS["clip"])["loss/contrastive"]
    assert steps.tolist() == [1, 2, 3, 4] and values.tolist() == [3.0, 2.0, 1.0, 0.5]


def test_jsonl_conversion_of_an_old_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [_hnr_record(s, 1.0 / s) for s in (20, 40, 60)]
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"step": 80, "tot'  # half-written
    (run / "log.jsonl").write_text(text)
    assert len(read_log(run / "log.jsonl")) == 3
    assert detect_schema(rows).name == "hnr"
    out, n = jsonl_to_tensorboard(run)
    assert out == run / "tensorboard" and n == 3
    got = _scalars(out)
    assert [s for s, _ in got["loss/total"]] == [20, 40, 60]
    assert "throughput/views_per_s" in got
    with pytest.raises(ValueError, match="overwrite"):  # converting twice would double steps
        jsonl_to_tensorboard(run)
    jsonl_to_tensorboard(run, overwrite=True)
    assert [s for s, _ in _scalars(out)["loss/total"]] == [20, 40, 60]
    with pytest.raises(ValueError, match="fields"):
        detect_schema([{"foo": 1}])


def test_clip_conversion_adds_the_zero_shot_evaluation(tmp_path):
    run = tmp_path / "clip"
    run.mkdir()
    rows = [
        {"step": s, "steps": 4, "loss": 2.0 - s / 4, "lr": 1e-3, "images_per_s": 9.0}
        for s in (2, 4)
    ]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = {"steps_done": 4, "zero_shot": {"top1": 0.5, "top5": 0.9, "room": {"top1": 0.7}}}
    (run / "summary.json").write_text(json.dumps(summary))
    out, _ = jsonl_to_tensorboard(run, tmp_path / "tb")
    got = _scalars(out)
    assert got["eval/zero_shot_top1"] == [(4, 0.5)] and got["eval/room_top1"][0][0] == 4
    assert [s for s, _ in got["optim/lr"]] == [2, 4]


def test_hnr_viz_log_draws_curves_and_converts(tmp_path, capsys):
    from hnr_taichi.cli.viz import main

    run = tmp_path / "pol"
    run.mkdir()
    rows = [
        {"iteration": i, "loss": 1.0 / i, "train_sr": 0.1 * i, "seconds": 2.0, "lr": 1e-4}
        for i in range(1, 6)
    ]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["log", str(run), "--tensorboard"]) == 0
    assert (run / "curves.png").stat().st_size > 5000
    assert [s for s, _ in _scalars(run / "tensorboard")["train/sr"]] == [1, 2, 3, 4, 5]
    assert "curves.png" in capsys.readouterr().out
    assert main(["log", str(tmp_path / "missing")]) == 1
