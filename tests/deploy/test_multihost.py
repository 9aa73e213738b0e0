"""Partitions by link down across the secure four-host star (issue 14, item 4): the compute host, and the
robot computer.

Runs ``goalreach experiment multihost --parts partition`` (services/experiments/multihost.py) as a child
process: robot computer, compute and operator hosts in network namespaces around the router's, over TLS
with the generated identities and ACL. While the robot drives to the first of two asphalt goals at 2x,
the compute host's veth link goes down for 6 robot seconds. The actuator, cut off from the supervisor,
must start its stale-command brake within T_lost and bring the speed under 1 cm/s within T_lost plus the
paper's bounded deceleration; after the link comes back the supervisor must be latched, the robot must
stay at rest until the operator acknowledges through the HTTP API, and the mission must then resume. (With
the ``hold`` failure policy the goal under way when the supervisor braked is aborted and the acknowledge
resumes with the next one: hence two goals.)

The robot computer's partition cuts robot and actuator apart too (each talks through the router), so only
the robot's own command watchdog can stop the drives: it must trip within its 0.2 s (plus two control
ticks and the time the link took to go down) and the speed must be under 1 cm/s within that plus the
valves' lag down to their deadband, the spring brakes' stop and one frame (services/experiments/
multihost.py ``watchdog_bound_s``, ``stop_bound_s``), measured from the robot's own flight record; the
watchdog must hold until the heal, and after it the same latch, rest, acknowledge and resume as above.

A child process, not this one: the experiment moves its main thread into the operator's namespace, and the
Zenoh runtime threads it starts there would stay there for every later test of this process. One run for
both parts; root only (skipped elsewhere with the reason). The experiment deletes its namespaces however it
ends; the test checks that none is left.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from services.experiments.netns import why_no_netns

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return {line.split()[0] for line in out.stdout.splitlines() if line.strip()}


def _run_parts(parts: str, out: Path) -> dict[str, Any]:
    """``goalreach experiment multihost --parts <parts>`` as a child process; its result."""
    reason = why_no_netns()
    if reason:
        pytest.skip(reason)
    before = _namespaces()
    argv = [
        sys.executable,
        "-m",
        "services.cli",
        "experiment",
        "multihost",
        "--parts",
        parts,
        "--goals",
        "2",
        "--speed",
        "2",
        "--out",
        str(out),
        "--json",
    ]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=240)
    left = sorted(n for n in _namespaces() - before if n.startswith("gr"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert not left, f"namespaces left behind: {left}"
    result: dict[str, Any] = json.loads(done.stdout)
    return result


@pytest.fixture(scope="module")
def partitions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Both partitions in one run of the experiment: one star of hosts and one set of identities (their
    bring-up is a third of a part's wall time); each part still starts its own stack."""
    return _run_parts("partition,partition_robot", tmp_path_factory.mktemp("multihost") / "out")


def test_compute_partition_by_link_down_brakes_latches_and_resumes_after_acknowledge(
    partitions: dict[str, Any],
) -> None:
    p = partitions["partition"]
    assert not p["notes"], p
    assert p["v_partition_mps"] > 0.1, p
    # Cut off from the supervisor, the actuator brakes on its own, within T_lost of robot time.
    assert p["actuator_brake_after_s"] is not None and p["actuator_brake_after_s"] <= p["T_lost_s"], p
    assert p["v_stopped_after_s"] is not None and p["v_stopped_after_s"] <= p["v_stop_bound_s"], p
    assert p["latched_after_heal"], f"the supervisor was not latched after the heal: {p}"
    assert p["stayed_at_rest"], f"the robot moved before the acknowledge: {p}"
    assert p["acknowledged"] and p["resumed"], f"the mission did not resume after the acknowledge: {p}"


def test_robot_computer_partition_stops_by_the_robots_watchdog_latches_and_resumes(
    partitions: dict[str, Any],
) -> None:
    p = partitions["partition_robot"]
    assert not p["notes"], p
    assert p["v_partition_mps"] > 0.1, p
    # Robot and actuator cannot reach each other: the robot's own watchdog stops the drives, on time.
    assert p["watchdog_after_s"] is not None and p["watchdog_after_s"] <= p["watchdog_bound_s"], p
    assert p["v_stopped_after_s"] is not None and p["v_stopped_after_s"] <= p["v_stop_bound_s"], p
    # Speed and yaw rate both settle within the physics' bound (tests/experiments/test_stop_bounds.py).
    assert p["stopped_after_s"] is not None and p["stopped_after_s"] <= p["stop_bound_s"], p
    assert p["watchdog_held"], f"the watchdog let go before the heal: {p}"
    assert p["max_v_partitioned_mps"] is not None and p["max_v_partitioned_mps"] < 0.01, p  # from rest on
    assert p["latched_after_heal"], f"the supervisor was not latched after the heal: {p}"
    assert p["stayed_at_rest"], f"the robot moved before the acknowledge: {p}"
    assert p["acknowledged"] and p["resumed"], f"the mission did not resume after the acknowledge: {p}"
