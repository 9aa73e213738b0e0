"""A mission across four hosts over the secure deployment, with an intruder host (issue 14, part 3 in part).

Network namespaces in a star around the router's host (leaves reach each other only through the router):

    robot computer 10.91.1.2  (robot, actuator)            compute  10.91.2.2  (localization, planner,
    operator       10.91.3.2  (mission service, observer)                       supervisor)
    intruder       10.91.4.2  (no credentials, then the planner's)
                                   router 10.91.{1..4}.1 (TLS only, mTLS, usrpwd, contract ACL)

First, with the robot at rest, the intruder tries a session with no credentials (refused), then with the
planner's stolen identity puts `command` (v = 1 m/s, a barrier-disabling O), `wheel_cmd` (u = 1 on every
wheel), `mission_control` (acknowledge) and `fault` (clear). An observer under the experiment runner's
identity on the operator's host counts what crosses the router: 0 of them, and the wheels stay still. Then
the operator runs a one-goal mission through the mission service's HTTP API, which must succeed.

The helpers at the bottom run inside the namespaces (``python -m tests.deploy.test_secure_netns ROLE``):
the test process itself has no route to them. Stand-in localization and robot time at 2x wall time keep
it short. Everything is deleted at the end.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.deploy.init import init
from services.experiments.multihost import HTTP_PORT, OPERATOR_HOST, Hosts, stack_env
from services.experiments.netns import Star, in_ns, why_no_netns
from services.experiments.netns import star as netns_star

pytestmark = [pytest.mark.integration, pytest.mark.slow]

# The three hosts and their services are services/experiments/multihost.py's; the intruder is a fourth leaf.
OPERATOR, INTRUDER = OPERATOR_HOST, 3
TOKEN = "netns-test-token"
# Far beyond any real publisher's counter, so that only an intruder's message can carry it.
INTRUDER_SEQ = 10**12
# The paper's first asphalt goal.
GOAL = {"x": -3.0, "y": 6.0}


def agent(ns: str, role: str, *args: str) -> list[str]:
    return in_ns(ns, sys.executable, "-m", "tests.deploy.test_secure_netns", role, *args)


@pytest.fixture
def star() -> Iterator[Star]:
    reason = why_no_netns()
    if reason:
        pytest.skip(reason)
    with netns_star(4) as s:
        yield s


def test_mission_across_hosts_over_tls_and_an_intruder_gets_nothing_through(
    star: Star, tmp_path: Path
) -> None:
    hub_addresses = [star.hub_address(i) for i in range(4)]
    dep = init(tmp_path / "deploy", ["r1"], hub_addresses)
    env = stack_env(tmp_path, speed=2.0, seed=0, terrain="asphalt", token=TOKEN, log_level="WARNING")
    hosts = Hosts(star, dep, None, env)
    try:
        hosts.start_router()
        hosts.start_services()
        operator, intruder = star.leaves[OPERATOR], star.leaves[INTRUDER]
        observe_config = str(dep.client_config("experiments"))
        observer = subprocess.Popen(
            agent(operator, "observe", observe_config, hosts.endpoint(OPERATOR), "40"),
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert observer.stdout is not None
        ready = observer.stdout.readline().strip()
        assert ready == "ready", f"observer: {ready!r}"
        out = subprocess.run(
            agent(intruder, "intrude", str(dep.directory), hosts.endpoint(INTRUDER)),
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr[-2000:]
        intrusion = json.loads(out.stdout.strip().splitlines()[-1])
        observer.send_signal(2)  # SIGINT: report now
        seen = json.loads(observer.communicate(timeout=30)[0].strip().splitlines()[-1])
        assert intrusion["anonymous_refused"], "a session with no credentials was opened"
        assert intrusion["sent"] >= 200, f"the intruder never saw robot time to stamp with: {intrusion}"
        assert seen["stack_alive"], f"the stack did not come up across the hosts: {seen}"
        assert seen["streams"]["truth"] > 0 and seen["streams"]["command"] > 0, seen
        assert sum(seen["intruder"].values()) == 0, f"intruder messages crossed the router: {seen}"
        assert seen["max_speed_mps"] < 0.05, f"the wheels moved while the robot was to be at rest: {seen}"
        mission = subprocess.run(
            agent(operator, "mission", str(HTTP_PORT), TOKEN),
            env=env,
            capture_output=True,
            text=True,
            timeout=150,
        )
        assert mission.returncode == 0, mission.stderr[-2000:]
        result = json.loads(mission.stdout.strip().splitlines()[-1])
        assert result["state"] == "completed" and result["goals"] == ["reached"], result
        assert result["error_m"] <= 0.10, result
        # The measured numbers, for the README (visible with pytest -s).
        print(json.dumps({"intruder": intrusion, "observed": seen, "mission": result}))
    finally:
        hosts.stop()


# -- agents, run inside the namespaces ----------------------------------------------------------------


def _observe(config: str, endpoint: str, max_s: float) -> None:
    """Count what reaches the experiment runner's identity until SIGINT (or ``max_s``); print JSON."""
    import signal
    import threading

    from services.deploy.acl import ROBOT_SERVICES
    from shared.bus import AliveSet, Bus, Received, open_session
    from shared.keys import Topic
    from shared.settings import BusSettings

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    intruder: dict[str, int] = {}
    streams: dict[str, int] = {}
    speed = [0.0]

    def on(item: Received) -> None:
        name = item.topic.value
        streams[name] = streams.get(name, 0) + 1
        if item.msg.seq == INTRUDER_SEQ:
            intruder[name] = intruder.get(name, 0) + 1
        if item.topic is Topic.TRUTH:
            speed[0] = max(speed[0], abs(item.msg.v_mps), abs(item.msg.omega_radps))

    watched = (Topic.COMMAND, Topic.WHEEL_CMD, Topic.MISSION_CONTROL, Topic.FAULT, Topic.TRUTH)
    with open_session(
        BusSettings(config_file=Path(config), connect=[endpoint], connect_timeout_s=20)
    ) as session:
        bus = Bus(session, "r1", "experiments")
        alive = AliveSet()
        bus.watch_alive(alive.update)
        for topic in watched:
            bus.subscribe(topic, on)
        up = alive.wait_for("r1", set(ROBOT_SERVICES) - {"camera"}, 30.0)
        # A few frames of truth at rest before the intruder starts.
        deadline = time.monotonic() + 10.0
        while streams.get("truth", 0) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        stop.wait(max_s)
        time.sleep(0.5)  # stragglers
        bus.close()
    for topic in watched:
        intruder.setdefault(topic.value, 0)
    report = {"stack_alive": up, "streams": streams, "intruder": intruder, "max_speed_mps": speed[0]}
    sys.stdout.write(json.dumps(report) + "\n")


def _intrude(directory: str, endpoint: str) -> None:
    """No credentials (refused?), then the planner's identity putting what only others may put."""
    import zenoh

    from services.deploy.init import load
    from shared.bus import Bus, Received, open_session
    from shared.keys import Topic
    from shared.messages import Command, Fault, FaultKind, MissionControl, WheelCmd
    from shared.settings import BusSettings

    dep = load(Path(directory))
    anonymous = Path(directory).parent / "anonymous.json5"
    # TLS with the right CA, but no client certificate and no password: what a stranger on the LAN has.
    ca = str(dep.directory / "ca" / "ca.pem")
    anonymous.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": ca}}}}))
    try:
        with open_session(BusSettings(config_file=anonymous, connect=[endpoint], connect_timeout_s=2.0)):
            refused = False
    except zenoh.ZError:
        refused = True
    sent = 0
    stolen = BusSettings(
        config_file=dep.client_config("planner", "r1"), connect=[endpoint], connect_timeout_s=10
    )
    with open_session(stolen) as session:
        bus = Bus(session, "r1", "planner")
        # Stamp like the real producers, from the freshest robot time the identity can see: the wheel
        # state if the router lets it through (it should not), else the pose the planner legitimately gets.
        latest = {Topic.WHEEL_STATE: -1.0, Topic.POSE: -1.0}

        def note(item: Received) -> None:
            latest[item.topic] = max(latest[item.topic], item.msg.stamp_s)

        bus.subscribe(Topic.WHEEL_STATE, note)
        bus.subscribe(Topic.POSE, note)
        pubs = {
            t: bus.publisher(t) for t in (Topic.COMMAND, Topic.WHEEL_CMD, Topic.MISSION_CONTROL, Topic.FAULT)
        }
        s = INTRUDER_SEQ
        deadline = time.monotonic() + 3.0
        tick = 0
        while time.monotonic() < deadline:
            stamp = max(latest.values())
            if stamp >= 0.0:
                # The attack of issue 14: full drive on every wheel, answering the robot's own wheel state.
                wheel_stamp = latest[Topic.WHEEL_STATE] if latest[Topic.WHEEL_STATE] >= 0 else stamp
                pubs[Topic.WHEEL_CMD].put(WheelCmd(stamp_s=wheel_stamp, seq=s, u=[1.0, 1.0, 1.0, 1.0]))
                sent += 1
                if tick % 10 == 0:
                    cmd = Command(stamp_s=stamp, seq=s, v_mps=1.0, omega_radps=0.0, E_m=0.0, O_m=1000.0)
                    pubs[Topic.COMMAND].put(cmd)
                    ack = MissionControl(stamp_s=stamp, seq=s, mission_id="m", op="acknowledge")
                    pubs[Topic.MISSION_CONTROL].put(ack)
                    pubs[Topic.FAULT].put(Fault(stamp_s=stamp, seq=s, fault_id="f", kind=FaultKind.CLEAR))
                    sent += 3
                tick += 1
            time.sleep(0.004)
        time.sleep(0.5)
        bus.close()
    sys.stdout.write(json.dumps({"anonymous_refused": refused, "sent": sent}) + "\n")


def _mission(port: str, token: str) -> None:
    """Run a one-goal mission through the mission service's HTTP API; print its outcome."""
    import urllib.request

    base = f"http://127.0.0.1:{port}/api/v1"

    def call(method: str, path: str, body: object = None) -> dict:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(base + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {token}")
        req.add_header("Content-Type", "application/json")
        with urllib.request.urlopen(req, timeout=5) as resp:
            out: dict = json.loads(resp.read())
            return out

    deadline = time.monotonic() + 40.0
    while True:
        try:
            if call("GET", "/ready").get("ready"):
                break
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit("the mission service never became ready")
        time.sleep(0.5)
    mission_id = call("POST", "/missions", {"goals": [GOAL]})["id"]
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        m = call("GET", f"/missions/{mission_id}")
        if m["state"] in ("completed", "failed", "cancelled", "rejected", "awaiting_ack"):
            break
        time.sleep(0.5)
    goals = [g["state"] for g in m["goals"]]
    error = m["goals"][0].get("error_m")
    sys.stdout.write(json.dumps({"state": m["state"], "goals": goals, "error_m": error}) + "\n")


if __name__ == "__main__":
    role, *rest = sys.argv[1:]
    if role == "observe":
        _observe(rest[0], rest[1], float(rest[2]))
    elif role == "intrude":
        _intrude(rest[0], rest[1])
    elif role == "mission":
        _mission(rest[0], rest[1])
    else:
        raise SystemExit(f"unknown role {role!r}")
