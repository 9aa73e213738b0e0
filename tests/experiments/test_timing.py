"""The per-hop breakdown of a run's timing records, on records whose latencies are known."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.experiments.timing import FRAME_CHAIN, TICK_CHAIN, hop_breakdown, read_timing


def write_records(directory: Path, ticks: int, step_s: float, extra_s: float) -> None:
    """Ticks of 10 ms: each event of a chain ``step_s`` after the previous; the planner ``extra_s`` slower."""
    lines: dict[str, list[str]] = {}
    start = 100.0
    for k in range(ticks):
        stamp = round(0.01 * k, 6)
        frame = k % 5 == 0
        chain = FRAME_CHAIN if frame else TICK_CHAIN
        t = start + 0.001 * k
        if frame:  # the frame tick's wheel state goes out with its truth
            lines.setdefault("robot", []).append(f"{t:.7f}\tput\twheel_state\t{stamp!r}")
        for i, (service, kind, topic) in enumerate(chain):
            if i:
                t += step_s + (extra_s if (service, kind) == ("planner", "put") else 0.0)
            lines.setdefault(service, []).append(f"{t:.7f}\t{kind}\t{topic}\t{stamp!r}")
        start += 0.01
    for service, rows in lines.items():
        (directory / f"{service}.timing.tsv").write_text("\n".join(rows) + "\n" + "12.5\tput\n")


def test_breakdown_gives_each_steps_median(tmp_path: Path) -> None:
    write_records(tmp_path, ticks=500, step_s=0.0002, extra_s=0.0003)
    b = hop_breakdown(tmp_path, skip_s=0.0)
    frame = b["frame_tick"]
    assert frame["samples"] == 100 and b["ordinary_tick"]["samples"] == 400
    steps = {row["event"]: row["step_ms"] for row in frame["steps"]}
    assert steps["planner put reference"] == pytest.approx(0.5)
    assert steps["localization rcv truth"] == pytest.approx(0.2)
    assert frame["total_ms"] == pytest.approx(9 * 0.2 + 0.3)
    assert b["ordinary_tick"]["total_ms"] == pytest.approx(3 * 0.2)
    assert b["tick_wall_ms_median"] == pytest.approx(11.0)  # 10 ms of stamps plus 1 ms drift per tick


def test_torn_lines_are_skipped(tmp_path: Path) -> None:
    (tmp_path / "robot.timing.tsv").write_text("1.0\tput\ttruth\t0.05\n2.0\tput\n")
    assert read_timing(tmp_path) == {50: {("robot", "put", "truth"): 1.0}}
