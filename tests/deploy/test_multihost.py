"""A partition of the compute host by link down, across the secure four-host star (issue 14, item 4).

Runs ``goalreach experiment multihost --parts partition`` (services/experiments/multihost.py) as a child
process: robot computer, compute and operator hosts in network namespaces around the router's, over TLS
with the generated identities and ACL. While the robot drives to the first of two asphalt goals at 2x,
the compute host's veth link goes down for 6 robot seconds. The actuator, cut off from the supervisor,
must start its stale-command brake within T_lost and bring the speed under 1 cm/s within T_lost plus the
paper's bounded deceleration; after the link comes back the supervisor must be latched, the robot must
stay at rest until the operator acknowledges through the HTTP API, and the mission must then resume. (With
the ``hold`` failure policy the goal under way when the supervisor braked is aborted and the acknowledge
resumes with the next one: hence two goals.)

A child process, not this one: the experiment moves its main thread into the operator's namespace, and the
Zenoh runtime threads it starts there would stay there for every later test of this process. About 40-50 s;
root only (skipped elsewhere with the reason). The experiment deletes its namespaces however it ends; the
test checks that none is left.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.experiments.netns import why_no_netns

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
    return {line.split()[0] for line in out.stdout.splitlines() if line.strip()}


def test_compute_partition_by_link_down_brakes_latches_and_resumes_after_acknowledge(tmp_path: Path) -> None:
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
        "partition",
        "--goals",
        "2",
        "--speed",
        "2",
        "--out",
        str(tmp_path / "out"),
        "--json",
    ]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stderr[-3000:]
    p = json.loads(done.stdout)["partition"]
    left = sorted(n for n in _namespaces() - before if n.startswith("gr"))
    assert not left, f"namespaces left behind: {left}"
    assert not p["notes"], p
    assert p["v_partition_mps"] > 0.1, p
    # Cut off from the supervisor, the actuator brakes on its own, within T_lost of robot time.
    assert p["actuator_brake_after_s"] is not None and p["actuator_brake_after_s"] <= p["T_lost_s"], p
    assert p["v_stopped_after_s"] is not None and p["v_stopped_after_s"] <= p["v_stop_bound_s"], p
    assert p["latched_after_heal"], f"the supervisor was not latched after the heal: {p}"
    assert p["stayed_at_rest"], f"the robot moved before the acknowledge: {p}"
    assert p["acknowledged"] and p["resumed"], f"the mission did not resume after the acknowledge: {p}"
