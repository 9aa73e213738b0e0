"""Distribution across hosts: router, robot and a controller in three network namespaces.

Topology (a star; the two leaves cannot reach each other, so everything crosses the router):

    ns C (controller) 10.91.2.2 --- 10.91.2.1 ns A (router) 10.91.1.1 --- 10.91.1.2 ns B (robot)

Traffic stays inside namespaces this test creates; they are deleted at the end.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from services.experiments.netns import in_ns, why_no_netns
from services.experiments.netns import star as netns_star
from services.launcher import ProcessGroup

pytestmark = pytest.mark.integration


@pytest.fixture
def star():
    reason = why_no_netns()
    if reason:
        pytest.skip(reason)
    with netns_star(2) as s:
        yield {"a": s.hub, "b": s.leaves[0], "c": s.leaves[1]}


def test_robot_and_controller_on_different_hosts_through_a_router(star) -> None:
    group = ProcessGroup()
    env = {**os.environ, "GOALREACH_LOG_LEVEL": "WARNING"}
    try:
        # The router listens on every interface of its host (IPv4: 0.0.0.0, not [::]).
        group.start(
            "router",
            in_ns(
                star["a"],
                sys.executable,
                "-m",
                "services.router",
                "--listen",
                "tcp/0.0.0.0:7447",
                "--log-level",
                "WARNING",
            ),
            env,
        )
        robot_env = {**env, "GOALREACH_ZENOH_CONNECT": "tcp/10.91.1.1:7447", "GOALREACH_CLOCK": "lockstep"}
        group.start("robot", in_ns(star["b"], sys.executable, "-m", "services.robot"), robot_env)
        code = (
            "import json, sys; from services.robot.bench import drive_remote; "
            "print(json.dumps(drive_remote(sys.argv[1], 2.0, pings=100)))"
        )
        out = subprocess.run(
            in_ns(star["c"], sys.executable, "-c", code, "tcp/10.91.2.1:7447"),
            env=env,
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert out.returncode == 0, out.stderr[-2000:]
        result = json.loads(out.stdout.strip().splitlines()[-1])
        assert result["robot_s"] >= 1.5 and result["ticks"] > 100
        assert result["raw_rtt_ms_median"] > 0
    finally:
        group.stop()


def test_leaf_hosts_cannot_reach_each_other_directly(star) -> None:
    """The point of the topology: without the router the robot is unreachable from the controller's host."""
    code = (
        "import errno, socket\n"
        "try:\n    socket.create_connection(('10.91.1.2', 7447), timeout=2)\nexcept OSError as e:\n"
        "    print(errno.errorcode.get(e.errno, 'timeout'))\nelse:\n    print('connected')"
    )
    out = subprocess.run(
        in_ns(star["c"], sys.executable, "-c", code), capture_output=True, text=True, timeout=20
    )
    assert out.stdout.strip() == "ENETUNREACH", out.stdout + out.stderr
