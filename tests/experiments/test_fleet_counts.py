"""`goalreach experiment fleet`'s counting: watchdog trips and resynchronisations per robot from the robot
simulators' own log lines (one process per robot, or one shared simulator naming each robot), and the
flags that choose the shared simulator and the traffic window."""

from __future__ import annotations

from pathlib import Path

from services.experiments.fleet import robot_log_counts, table


def test_watchdog_trips_and_resyncs_are_counted_for_the_robot_each_line_names(tmp_path: Path) -> None:
    (tmp_path / "robot.log").write_text(
        "2026-12-18 10:00:00,000 robot WARNING services.robot.node: r1: command watchdog tripped at 0.21 s "
        "robot time (no wheel command for 0.20 s)\n"
        "2026-12-18 10:00:01,000 robot WARNING services.robot.node: r2: command watchdog tripped at 3.00 s\n"
        "2026-12-18 10:00:02,000 robot WARNING services.robot.node: real-time loop fell 0.61 s behind; "
        "resynchronising (r1, r2, west-3)\n"
        "2026-12-18 10:00:03,000 robot WARNING services.robot.node: r2: wheel command stamped 0.000 s at "
        "robot time 0.190 s not applied (1 so far)\n"
    )
    (tmp_path / "robot.r4.log").write_text(
        "x robot WARNING services.robot.node: r4: command watchdog tripped at 1.00 s\n"
        "x robot WARNING services.robot.node: real-time loop fell 0.70 s behind; resynchronising (r4)\n"
    )
    # Another service's log never counts, whatever it says.
    (tmp_path / "actuator.r1.log").write_text("r1: command watchdog tripped at 9 s\n")
    got = robot_log_counts(sorted(tmp_path.glob("*.log")))
    assert got == {
        "r1": {"watchdog": 1, "resync": 1},
        "r2": {"watchdog": 1, "resync": 1},
        "west-3": {"watchdog": 0, "resync": 1},
        "r4": {"watchdog": 1, "resync": 1},
    }


def test_the_experiment_takes_the_shared_simulator_and_names_it_in_the_table() -> None:
    from services.cli import build_parser

    args = build_parser().parse_args(["experiment", "fleet", "--shared-simulator", "--traffic-seconds", "0"])
    assert args.shared_simulator and args.traffic_seconds == 0.0
    plain = build_parser().parse_args(["experiment", "fleet"])
    assert not plain.shared_simulator and plain.traffic_seconds == 10.0
    result = {
        "runs": [],
        "largest_ok": 0,
        "cpu_count": 2,
        "speed": 1.0,
        "seconds": 60.0,
        "control_nice": None,
    }
    assert "one shared robot simulator" in table({**result, "shared_simulator": True})
    assert "a robot process each" in table({**result, "shared_simulator": False})
