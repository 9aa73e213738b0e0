"""The flight recorder: what a bus publishes lands in its service's record, and reads back as messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.bus import Bus, Recorder, open_session, read_record
from shared.keys import Topic
from shared.messages import Clock, Pose, Reference
from shared.settings import BusSettings, RecordSettings, Settings, SettingsError


def test_a_bus_records_what_it_publishes_on_the_chosen_topics(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "rec", "planner", frozenset({Topic.REFERENCE}))
    with open_session(BusSettings(mode="peer", connect=[])) as session:
        bus = Bus(session, "r1", "planner", recorder)
        refs = bus.publisher(Topic.REFERENCE)
        clock = bus.publisher(Topic.CLOCK)
        for k in range(5):
            refs.put(Reference(stamp_s=0.05 * k, v_mps=0.1 * k, omega_radps=-0.01 * k))
            clock.put(Clock(stamp_s=0.05 * k))
        bus.close()  # flushes the record
        refs_after_close = bus.publisher(Topic.REFERENCE)
        refs_after_close.put(Reference(stamp_s=9.0, v_mps=0.0, omega_radps=0.0))
    got = list(read_record(tmp_path / "rec" / "planner.jsonl"))
    assert [t for t, _ in got] == [Topic.REFERENCE] * 5, "only the chosen topic, nothing after close"
    msgs = [m for _, m in got]
    assert all(isinstance(m, Reference) for m in msgs)
    assert [m.v_mps for m in msgs] == pytest.approx([0.1 * k for k in range(5)])
    assert [m.seq for m in msgs] == list(range(5)), "the record holds the payload as sent, seq included"


def test_a_torn_last_line_is_skipped_and_appending_keeps_earlier_runs(tmp_path: Path) -> None:
    first = Recorder(tmp_path, "localization")
    first.write(Topic.POSE, Pose(stamp_s=0.05, x_m=1.0, y_m=2.0, theta_rad=0.1).model_dump_json().encode())
    first.close()
    second = Recorder(tmp_path, "localization")
    second.write(Topic.POSE, Pose(stamp_s=0.10, x_m=1.5, y_m=2.0, theta_rad=0.1).model_dump_json().encode())
    second.close()
    with (tmp_path / "localization.jsonl").open("ab") as f:
        f.write(b'{"topic":"pose","msg":{"stamp_s":0.15,"x_m":')  # a process killed mid-write
    got = [m for _, m in read_record(tmp_path / "localization.jsonl")]
    assert [m.stamp_s for m in got] == [0.05, 0.10]
    assert not list(tmp_path.glob("never*.jsonl")) and Recorder(tmp_path, "never").path.exists() is False


def test_record_settings_come_from_the_environment_and_reject_unknown_topics(tmp_path: Path) -> None:
    env = {"GOALREACH_RECORD_DIR": str(tmp_path), "GOALREACH_RECORD_TOPICS": "pose, truth"}
    s = Settings.from_env(env)
    assert s.record == RecordSettings(directory=tmp_path, topics=["pose", "truth"])
    assert Settings.from_env(s.to_env()) == s
    assert Settings().record.directory is None and Recorder.from_settings(Settings().record, "x") is None
    with pytest.raises(SettingsError, match="record.topics"):
        Settings.from_env({"GOALREACH_RECORD_DIR": str(tmp_path), "GOALREACH_RECORD_TOPICS": "poses"})
