"""Where a lockstep run's wall time goes: per-hop latencies from the services' timing records.

With ``GOALREACH_RECORD_TIMING`` on, every service's :class:`shared.bus.Recorder` notes the monotonic time
(one clock for all processes of a host) of every put and of every callback entry, with the message's robot
stamp. Messages that answer each other carry the same stamp, so one stamp's events are one causal chain:

* a camera-frame tick (stamp a multiple of T_s): robot puts truth -> localization receives it, puts the pose
  -> planner receives it, puts the reference -> supervisor receives it, puts the command -> actuator receives
  it, puts the wheel command -> robot receives it;
* an ordinary tick: robot puts the wheel state -> actuator receives it, puts the wheel command -> robot
  receives it.

For each step the breakdown gives the median over the run of that step's duration (a ``rcv`` step is the
transport between two processes, a ``put`` step the receiving service's own work), and the robot's
turnaround (answer in -> next state out).
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

Event = tuple[str, str, str]  # (service, put|rcv, topic)

FRAME_CHAIN: tuple[Event, ...] = (
    ("robot", "put", "truth"),
    ("localization", "rcv", "truth"),
    ("localization", "put", "pose"),
    ("planner", "rcv", "pose"),
    ("planner", "put", "reference"),
    ("supervisor", "rcv", "reference"),
    ("supervisor", "put", "command"),
    ("actuator", "rcv", "command"),
    ("actuator", "put", "wheel_cmd"),
    ("robot", "rcv", "wheel_cmd"),
)
TICK_CHAIN: tuple[Event, ...] = (
    ("robot", "put", "wheel_state"),
    ("actuator", "rcv", "wheel_state"),
    ("actuator", "put", "wheel_cmd"),
    ("robot", "rcv", "wheel_cmd"),
)


def read_timing(directory: Path) -> dict[int, dict[Event, float]]:
    """Every service's timing events by stamp (integer milliseconds); the first of each event per stamp."""
    events: dict[int, dict[Event, float]] = defaultdict(dict)
    for path in sorted(directory.glob("*.timing.tsv")):
        service = path.name.removesuffix(".timing.tsv")
        for line in path.read_text().splitlines():
            try:
                t, kind, topic, stamp = line.split("\t")
                key = round(float(stamp) * 1000.0)
                wall = float(t)
            except ValueError:
                continue  # a torn last line
            events[key].setdefault((service, kind, topic), wall)
    return dict(events)


def _chain(
    events: dict[int, dict[Event, float]], stamps: list[int], chain: tuple[Event, ...]
) -> dict[str, Any]:
    steps: list[list[float]] = [[] for _ in chain[1:]]
    totals: list[float] = []
    for k in stamps:
        e = events.get(k, {})
        if not all(c in e for c in chain):
            continue
        for i, (a, b) in enumerate(zip(chain, chain[1:], strict=False)):
            steps[i].append(e[b] - e[a])
        totals.append(e[chain[-1]] - e[chain[0]])
    rows = [
        {
            "event": " ".join(b),
            "kind": "transport" if b[1] == "rcv" else "work",
            "step_ms": 1e3 * statistics.median(s) if s else None,
        }
        for b, s in zip(chain[1:], steps, strict=True)
    ]
    return {
        "start": " ".join(chain[0]),
        "steps": rows,
        "total_ms": 1e3 * statistics.median(totals) if totals else None,
        "samples": len(totals),
    }


def hop_breakdown(
    directory: Path, frame_s: float = 0.05, tick_s: float = 0.01, skip_s: float = 1.0
) -> dict[str, Any]:
    """The per-hop medians of a run's timing records (the first ``skip_s`` of robot time left out)."""
    events = read_timing(directory)
    frame_ms, tick_ms = round(frame_s * 1000), round(tick_s * 1000)
    stamps = sorted(k for k in events if k >= skip_s * 1000)
    frames = [k for k in stamps if k % frame_ms == 0]
    ordinary = [k for k in stamps if k % frame_ms != 0]
    turnaround, cycle = [], []
    answer, state = ("robot", "rcv", "wheel_cmd"), ("robot", "put", "wheel_state")
    for k in stamps:
        here, after = events[k], events.get(k + tick_ms, {})
        if answer in here and state in after:
            turnaround.append(after[state] - here[answer])
        if state in here and state in after:
            cycle.append(after[state] - here[state])
    return {
        "frame_tick": _chain(events, frames, FRAME_CHAIN),
        "ordinary_tick": _chain(events, ordinary, TICK_CHAIN),
        "robot_turnaround_ms": 1e3 * statistics.median(turnaround) if turnaround else None,
        "tick_wall_ms_median": 1e3 * statistics.median(cycle) if cycle else None,
        "tick_wall_ms_mean": 1e3 * statistics.fmean(cycle) if cycle else None,
    }


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} ms"


def breakdown_table(b: dict[str, Any]) -> str:
    """A readable table of :func:`hop_breakdown`."""
    lines = []
    for name in ("frame_tick", "ordinary_tick"):
        chain = b[name]
        lines.append(f"{name.replace('_', ' ')} (from {chain['start']}; {chain['samples']} samples):")
        for row in chain["steps"]:
            lines.append(f"  {row['event']:<32} {row['kind']:<9} {_ms(row['step_ms'])}")
        lines.append(f"  {'total':<32} {'':<9} {_ms(chain['total_ms'])}")
    lines.append(f"robot turnaround {_ms(b['robot_turnaround_ms'])}; wall time per tick: median")
    lines[-1] += f" {_ms(b['tick_wall_ms_median'])}, mean {_ms(b['tick_wall_ms_mean'])}"
    return "\n".join(lines)
