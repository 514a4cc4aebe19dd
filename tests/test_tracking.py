"""Experiment trackers through ``report_to``: a one-iteration RICOL run of a tiny model logs to
TensorBoard and to Trackio (both local), and the per-iteration metrics are read back from what
each wrote."""

from __future__ import annotations

import math
import sys

import pytest
from test_trainer import trainer_for

# Logged at the iteration's start; added to metrics.json only once the update is done.
AFTER_THE_UPDATE = ("time/train", "fit/kl_target_after")


def logged_record(trainer) -> dict[str, float]:
    """The first iteration's metrics as they were logged (``train/`` prefixed, as the trackers
    receive them from transformers)."""
    record = trainer.iteration_records()[0]
    return {f"train/{k}": float(v) for k, v in record.items()
            if k not in AFTER_THE_UPDATE and isinstance(v, (int, float)) and not isinstance(v, bool)}


def losses(trainer) -> list[float]:
    return [e["loss"] for e in trainer.state.log_history if "loss" in e]


def test_report_to_tensorboard(tmp_path, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    monkeypatch.delenv("TENSORBOARD_LOGGING_DIR", raising=False)   # the default: output_dir/runs/<time_host>
    trainer = trainer_for(tmp_path, report_to=["tensorboard"])
    assert trainer.args.report_to == ["tensorboard"]
    trainer.train()
    runs = list((tmp_path / "out" / "runs").iterdir())
    assert len(runs) == 1
    events = EventAccumulator(str(runs[0]))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    expected = logged_record(trainer)
    assert {"train/success_rate", "train/feedback_fraction", "train/advantage/mean", "train/time/rollout"} <= set(expected)
    assert set(expected) <= tags
    for tag, value in expected.items():
        (event,) = events.Scalars(tag)   # one iteration: one point, at step 0
        assert event.step == 0 and math.isclose(event.value, value, rel_tol=1e-5, abs_tol=1e-7), tag
    record = trainer.iteration_records()[0]
    for key in AFTER_THE_UPDATE:   # logged once the update is done
        (event,) = events.Scalars(f"train/{key}")
        assert math.isclose(event.value, record[key], rel_tol=1e-5), key
    assert [e.value for e in events.Scalars("train/loss")] == pytest.approx(losses(trainer), rel=1e-5)
    assert [e.step for e in events.Scalars("train/loss")] == list(range(1, trainer.state.global_step + 1))


def test_report_to_trackio_local(tmp_path, monkeypatch):
    # Trackio reads TRACKIO_DIR when it is imported: a fresh import puts its database in tmp_path
    monkeypatch.setenv("TRACKIO_DIR", str(tmp_path / "trackio"))
    for name in ("TRACKIO_SPACE_ID", "TRACKIO_SERVER_URL", "TRACKIO_BUCKET_ID"):
        monkeypatch.delenv(name, raising=False)   # local mode: no Space, no server, no bucket
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    for name in [m for m in sys.modules if m == "trackio" or m.startswith("trackio.")]:
        monkeypatch.delitem(sys.modules, name)

    trainer = trainer_for(tmp_path, report_to=["trackio"], project="ricol-tests", run_name="one-iteration")
    trainer.train()

    import trackio.utils
    from trackio.sqlite_storage import SQLiteStorage

    assert trackio.utils.TRACKIO_DIR == tmp_path / "trackio"
    assert SQLiteStorage.get_project_db_path("ricol-tests").is_relative_to(tmp_path)
    assert SQLiteStorage.get_runs("ricol-tests") == ["one-iteration"]
    logs = SQLiteStorage.get_logs("ricol-tests", "one-iteration")
    expected = logged_record(trainer)
    first = logs[0]   # the iteration's record, logged before its first optimizer step
    assert first["train/global_step"] == 0
    for key, value in expected.items():
        assert math.isclose(first[key], value, rel_tol=1e-9, abs_tol=1e-12), key
    assert [e["train/loss"] for e in logs if "train/loss" in e] == pytest.approx(losses(trainer))
