"""The secure deployment (issue 14): TLS, mutual TLS, user/password and contract-derived access control.

Everything runs against a real router process (`goalreach router --config <generated>`) on 127.0.0.1 with
the files `goalreach deploy init` generates; sessions are opened through goalreach's own bus plumbing
(:func:`shared.bus.open_session` with ``GOALREACH_ZENOH_CONFIG``-style settings). Refused sessions give up
after a short connect timeout, and every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509

from services.deploy import acl
from services.deploy.init import DeployError, Deployment, init, read_config
from services.deploy.secure import prepare
from services.launcher import ProcessGroup, endpoint_host_port, service_argv, wait_port
from shared.bus import AliveSet, Bus, Received, open_session
from shared.keys import Topic, key
from shared.messages import Command, Fault, FaultKind, Message, MissionControl, WheelCmd, WheelState
from shared.net import free_port
from shared.settings import BusSettings

pytestmark = pytest.mark.integration

ROBOTS = ["r1", "r2"]
# A refused session fails after this long instead of Zenoh's default of retrying for ever.
REFUSE_TIMEOUT_S = 1.0
# Far beyond any real publisher's counter, so that only an intruder's message can carry it.
INTRUDER_SEQ = 10**12
SENTINEL_SEQ = 1


def put_until(pub: Any, msg: Message, done: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Keep putting ``msg`` until ``done()``: publishers learn of new subscribers asynchronously."""

    def step() -> bool:
        pub.put(msg)
        return done()

    return wait_until(step, timeout_s)


def wait_until(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Deployment:
    return init(tmp_path_factory.mktemp("secure") / "deploy", ROBOTS, ["router.example", "10.91.1.1"])


@pytest.fixture(scope="module")
def secure_router(deployment: Deployment) -> Iterator[str]:
    """The generated router config, served by goalreach's router process on a free loopback port."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    group = ProcessGroup()
    argv = ["--config", str(deployment.router_config()), "--listen", endpoint, "--log-level", "WARNING"]
    group.start("router", service_argv("router", argv), os.environ)
    try:
        wait_port(*endpoint_host_port(endpoint), timeout_s=15.0)
        yield endpoint
    finally:
        group.stop()


def variant(deployment: Deployment, tmp: Path, who: str, change: Callable[[dict[str, Any]], None]) -> Path:
    """A copy of identity ``who``'s client config with ``change`` applied (a stolen or broken identity)."""
    conf = read_config(deployment.directory / "identities" / who / "zenoh.json5")
    change(conf)
    path = tmp / f"{who}-{len(list(tmp.iterdir()))}.json5"
    path.write_text(json.dumps(conf))
    return path


class Sessions:
    """Opens goalreach buses under given identities; closes them all at the end."""

    def __init__(self, deployment: Deployment, endpoint: str) -> None:
        self.deployment = deployment
        self.endpoint = endpoint
        self._stack = ExitStack()

    def settings(self, config: Path, endpoint: str | None = None, timeout_s: float = 10.0) -> BusSettings:
        return BusSettings(
            config_file=config, connect=[endpoint or self.endpoint], connect_timeout_s=timeout_s
        )

    def open(self, config: Path, endpoint: str | None = None, timeout_s: float = 10.0) -> zenoh.Session:
        return self._stack.enter_context(open_session(self.settings(config, endpoint, timeout_s)))

    def bus(self, service: str, robot_id: str | None = "r1", *, as_robot: str = "r1") -> Bus:
        """A bus of identity ``service`` (of ``robot_id``) that speaks for robot ``as_robot``."""
        rid = None if service in acl.FLEET_SERVICES else robot_id
        session = self.open(self.deployment.client_config(service, rid))
        bus = Bus(session, as_robot, service)
        self._stack.callback(bus.close)
        return bus

    def close(self) -> None:
        self._stack.close()


@pytest.fixture
def sessions(deployment: Deployment, secure_router: str) -> Iterator[Sessions]:
    s = Sessions(deployment, secure_router)
    try:
        yield s
    finally:
        s.close()


class Collector:
    """Thread-safe record of what a subscriber received."""

    def __init__(self) -> None:
        self.items: list[Received] = []
        self._lock = threading.Lock()

    def push(self, item: Received) -> None:
        with self._lock:
            self.items.append(item)

    def seqs(self, topic: Topic) -> list[int]:
        with self._lock:
            return [r.msg.seq for r in self.items if r.topic == topic]


def sample(topic: Topic, seq: int) -> Message:
    """A valid message of ``topic``: the harmful ones of issue 14 (full drive, spoofed E/O, acknowledge)."""
    stamp = 1.0 + seq % 1000
    if topic is Topic.WHEEL_CMD:
        return WheelCmd(stamp_s=stamp, seq=seq, u=[1.0, 1.0, 1.0, 1.0])
    if topic is Topic.COMMAND:
        return Command(stamp_s=stamp, seq=seq, v_mps=1.0, omega_radps=0.0, E_m=0.0, O_m=1000.0)
    if topic is Topic.WHEEL_STATE:
        return WheelState(stamp_s=stamp, seq=seq, wheel_speed_mps=[0.0, 0.0, 0.0, 0.0])
    if topic is Topic.MISSION_CONTROL:
        return MissionControl(stamp_s=stamp, seq=seq, mission_id="m1", op="acknowledge")
    if topic is Topic.FAULT:
        return Fault(stamp_s=stamp, seq=seq, fault_id="f1", kind=FaultKind.CLEAR)
    raise ValueError(topic)


# -- generation -----------------------------------------------------------------------------------


def test_init_writes_secrets_owner_only_and_a_verifiable_chain(deployment: Deployment) -> None:
    root = deployment.directory
    ca = x509.load_pem_x509_certificate((root / "ca" / "ca.pem").read_bytes())
    secret_files = [root / "ca" / "ca.key", root / "router" / "key.pem", root / "router" / "users.txt"]
    for service, rid in acl.identities(ROBOTS):
        folder = root / "identities" / acl.identity(service, rid)
        secret_files += [folder / "key.pem", folder / "zenoh.json5"]
        cert = x509.load_pem_x509_certificate((folder / "cert.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == acl.identity(service, rid)
    for path in secret_files:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == 0o600, f"{path} is {oct(mode)}: secrets must be owner-only"
    router = x509.load_pem_x509_certificate((root / "router" / "cert.pem").read_bytes())
    router.verify_directly_issued_by(ca)
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    names = set(sans.get_values_for_type(x509.DNSName)) | {
        str(a) for a in sans.get_values_for_type(x509.IPAddress)
    }
    assert {"localhost", "127.0.0.1", "router.example", "10.91.1.1"} <= names
    assert "*" in (root / ".gitignore").read_text().splitlines(), "git must ignore the whole folder"
    users = (root / "router" / "users.txt").read_text().split()
    assert len(users) == len(acl.identities(ROBOTS))
    passwords = [line.split(":", 1)[1] for line in users]
    assert len(set(passwords)) == len(passwords) and all(len(p) >= 32 for p in passwords)
    for service, rid in acl.identities(ROBOTS):
        user, password = deployment.credentials(service, rid)
        assert f"{user}:{password}" in users
        # Zenoh itself must accept every generated file.
        zenoh.Config.from_file(str(deployment.client_config(service, rid)))
    zenoh.Config.from_file(str(deployment.router_config()))


def test_init_refuses_a_folder_that_is_not_empty(deployment: Deployment) -> None:
    with pytest.raises(DeployError, match="not empty"):
        init(deployment.directory, ROBOTS)


def test_init_cli_reports_json_and_configs_follow_base(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli import main

    folder = tmp_path / "d"
    assert main(["deploy", "init", str(folder), "--robots", "r1,r2", "--base", "/srv/gr", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robots"] == ["r1", "r2"] and set(out["identities"]) == {
        acl.identity(s, r) for s, r in acl.identities(["r1", "r2"])
    }
    # The configs name their files where the folder will sit on the hosts, not where it was generated.
    tls = read_config(folder / "identities" / "planner.r2" / "zenoh.json5")["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == "/srv/gr/identities/planner.r2/cert.pem"
    router = read_config(folder / "router" / "zenoh.json5")
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/srv/gr/router/users.txt"
    assert main(["deploy", "init", str(folder)]) == 2  # not empty any more


def test_acl_gives_each_safety_key_exactly_its_producers(deployment: Deployment) -> None:
    """The issue's table, checked on the generated router config (not on the contract it came from)."""
    conf = read_config(deployment.router_config())
    rules = {r["id"]: r for r in conf["access_control"]["rules"]}
    assert conf["access_control"]["enabled"] is True
    assert conf["access_control"]["default_permission"] == "deny"
    put_by: dict[str, set[str]] = {}
    token_by: dict[str, set[str]] = {}
    for policy in conf["access_control"]["policies"]:
        (who,) = policy["subjects"]
        for rule in (rules[r] for r in policy["rules"]):
            assert rule["permission"] == "allow"
            if rule["flows"] == ["ingress"] and "put" in rule["messages"]:
                for k in rule["key_exprs"]:
                    put_by.setdefault(k, set()).add(who)
            if rule["flows"] == ["ingress"] and "liveliness_token" in rule["messages"]:
                for k in rule["key_exprs"]:
                    token_by.setdefault(k, set()).add(who)
    only = {
        Topic.COMMAND: {"supervisor.{r}"},
        Topic.WHEEL_CMD: {"actuator.{r}"},
        Topic.WHEEL_STATE: {"robot.{r}"},
        Topic.TRUTH: {"robot.{r}"},
        Topic.CLOCK: {"robot.{r}"},
        Topic.MISSION_GOAL: {"mission", "experiments"},
        Topic.MISSION_CONTROL: {"mission", "experiments"},
        Topic.FAULT: {"mission", "experiments"},
    }
    for r in ROBOTS:
        for topic, who in only.items():
            assert put_by.get(key(r, topic)) == {w.format(r=r) for w in who}, topic
        for service in acl.ROBOT_SERVICES:
            assert token_by[f"goalreach/{r}/alive/{service}"] == {f"{service}.{r}"}
        assert token_by[f"goalreach/{r}/alive/mission"] == {"mission"}
    assert not [k for k in put_by if "*" in k], "no identity may put on a wildcard"
    assert not [k for k in token_by if "*" in k], "no identity may hold a token on a wildcard"
    # Each identity is matched by its user name and its certificate's common name together.
    for subject in conf["access_control"]["subjects"]:
        assert subject["usernames"] == subject["cert_common_names"] == [subject["id"]]


def test_contract_covers_every_topic_and_rejects_gaps() -> None:
    acl.check_contract()
    partial = {t: f for t, f in acl.CONTRACT.items() if t is not Topic.TELEMETRY}
    with pytest.raises(acl.ContractError, match="telemetry"):
        acl.access_control(ROBOTS, partial)


def test_up_secure_without_a_folder_generates_a_fresh_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    first = prepare("", "r1")
    assert first.directory.is_relative_to(tmp_path / "runs") and first.router_config().exists()
    again = prepare(str(first.directory), "r1")  # an existing folder is reused, not regenerated
    assert again.credentials("planner", "r1") == first.credentials("planner", "r1")
    with pytest.raises(DeployError, match="r7"):
        prepare(str(first.directory), "r7")


# -- a real router with the generated config -------------------------------------------------------


def test_identity_publishes_and_receives_its_own_keys(sessions: Sessions) -> None:
    supervisor = sessions.bus("supervisor")
    actuator = sessions.bus("actuator")
    got = Collector()
    actuator.subscribe(Topic.COMMAND, got.push)
    seen = AliveSet()
    supervisor.watch_alive(seen.update)
    actuator.declare_alive()
    pub = supervisor.publisher(Topic.COMMAND)
    assert seen.wait_for("r1", {"actuator"}, 5.0), "the actuator's token did not reach the supervisor"
    # Publishers learn of subscribers asynchronously: keep sending until one arrives (bounded).
    ok = put_until(pub, sample(Topic.COMMAND, SENTINEL_SEQ), lambda: bool(got.seqs(Topic.COMMAND)))
    assert ok, "a command from the supervisor never reached the actuator"
    # The fleet-wide mission identity watches every robot's tokens through goalreach/*/alive/*.
    fleet = AliveSet()
    sessions.bus("mission").watch_alive(fleet.update, robot_id="*")
    sessions.bus("planner", "r2", as_robot="r2").declare_alive()
    assert fleet.wait_for("r2", {"planner"}, 5.0) and fleet.wait_for("r1", {"actuator"}, 5.0)


def _no_cert(conf: dict[str, Any]) -> None:
    tls = conf["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    tls["enable_mtls"] = False


def _wrong_password(conf: dict[str, Any]) -> None:
    conf["transport"]["auth"]["usrpwd"]["password"] = (
        "guessed-" + conf["transport"]["auth"]["usrpwd"]["password"]
    )


def _no_password(conf: dict[str, Any]) -> None:
    del conf["transport"]["auth"]


@pytest.mark.parametrize(
    "case", ["no client certificate", "wrong password", "no credentials", "foreign CA", "plain tcp"]
)
def test_session_without_valid_credentials_cannot_join(
    case: str, sessions: Sessions, deployment: Deployment, tmp_path: Path
) -> None:
    endpoint = sessions.endpoint
    if case == "no client certificate":
        config = variant(deployment, tmp_path, "planner.r1", _no_cert)
    elif case == "wrong password":
        config = variant(deployment, tmp_path, "supervisor.r1", _wrong_password)
    elif case == "no credentials":
        config = variant(deployment, tmp_path, "supervisor.r1", _no_password)
    elif case == "foreign CA":
        # A complete, self-consistent identity of another deployment: same names, other CA.
        other = init(tmp_path / "other", ["r1"])
        config = other.client_config("supervisor", "r1")
    else:
        # Zenoh's defaults: plain tcp, no TLS, no credentials; the router only speaks TLS.
        config = tmp_path / "plain.json5"
        config.write_text("{}")
        endpoint = "tcp/" + endpoint.split("/", 1)[1]
    started = time.monotonic()
    with pytest.raises(zenoh.ZError):
        sessions.open(config, endpoint, timeout_s=REFUSE_TIMEOUT_S)
    assert time.monotonic() - started < 10.0


def test_secure_router_refuses_to_listen_on_plain_tcp(deployment: Deployment) -> None:
    argv = service_argv(
        "router",
        ["--config", str(deployment.router_config()), "--listen", f"tcp/127.0.0.1:{free_port()}"],
    )
    out = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    assert out.returncode != 0 and "Unsupported protocol: tcp" in out.stderr, out.stderr[-1000:]


def test_client_refuses_a_router_whose_certificate_does_not_name_the_host_it_dialled(
    deployment: Deployment, sessions: Sessions
) -> None:
    """The same router config on 127.0.0.2, a loopback address its certificate does not name: a valid
    identity refuses it (on 127.0.0.1, which it names, the same identity joins: every other test)."""
    endpoint = f"tls/127.0.0.2:{free_port()}"
    group = ProcessGroup()
    argv = ["--config", str(deployment.router_config()), "--listen", endpoint, "--log-level", "WARNING"]
    group.start("router", service_argv("router", argv), os.environ)
    try:
        wait_port(*endpoint_host_port(endpoint), timeout_s=15.0)
        with pytest.raises(zenoh.ZError):
            sessions.open(deployment.client_config("robot", "r1"), endpoint, timeout_s=REFUSE_TIMEOUT_S)
    finally:
        group.stop()


INTRUDED = (Topic.COMMAND, Topic.WHEEL_CMD, Topic.WHEEL_STATE, Topic.MISSION_CONTROL, Topic.FAULT)


def test_authenticated_identity_cannot_put_keys_it_does_not_produce(
    sessions: Sessions, deployment: Deployment, tmp_path: Path
) -> None:
    """Every identity of the deployment except the producers puts each safety key of r1: none arrives."""
    # Observers: the real consumers and the experiment runner (which consumes every key) in own sessions.
    observers = {
        Topic.COMMAND: sessions.bus("actuator"),
        Topic.WHEEL_CMD: sessions.bus("robot"),
        Topic.WHEEL_STATE: sessions.bus("actuator"),
        Topic.MISSION_CONTROL: sessions.bus("supervisor"),
        Topic.FAULT: sessions.bus("localization"),
    }
    got = Collector()
    everything = Collector()
    runner = sessions.bus("experiments")
    for topic, bus in observers.items():
        bus.subscribe(topic, got.push)
        runner.subscribe(topic, everything.push)
    intruders: list[tuple[str, Bus]] = [
        (acl.identity(s, r), sessions.bus(s, r)) for s, r in acl.identities(ROBOTS)
    ]
    # A planner's certificate with the supervisor's password: two halves of two identities are nobody.
    user, password = deployment.credentials("supervisor", "r1")
    mixed = variant(
        deployment,
        tmp_path,
        "planner.r1",
        lambda c: c["transport"]["auth"].update(usrpwd={"user": user, "password": password}),
    )
    intruders.append(("planner cert + supervisor password", Bus(sessions.open(mixed), "r1", "planner")))
    legit = {
        t: {acl.identity(s, None if s in acl.FLEET_SERVICES else "r1") for s in acl.CONTRACT[t].producers}
        for t in INTRUDED
    }
    publishers = [
        (who, topic, bus.publisher(topic))
        for who, bus in intruders
        for topic in INTRUDED
        if who not in legit[topic]
    ]
    assert len(publishers) > 5 * len(INTRUDED)
    for _ in range(3):
        for _, topic, pub in publishers:
            pub.put(sample(topic, INTRUDER_SEQ))
        time.sleep(0.05)
    # Then the legitimate producer of each key: once its message is in, the intruders' (sent earlier,
    # over links just as idle) have had their chance to arrive as well.
    producers = {
        Topic.COMMAND: sessions.bus("supervisor").publisher(Topic.COMMAND),
        Topic.WHEEL_CMD: sessions.bus("actuator").publisher(Topic.WHEEL_CMD),
        Topic.WHEEL_STATE: sessions.bus("robot").publisher(Topic.WHEEL_STATE),
        Topic.MISSION_CONTROL: sessions.bus("mission").publisher(Topic.MISSION_CONTROL),
        Topic.FAULT: sessions.bus("mission").publisher(Topic.FAULT),
    }

    def all_sentinels() -> bool:
        for topic, pub in producers.items():
            if SENTINEL_SEQ not in got.seqs(topic):
                pub.put(sample(topic, SENTINEL_SEQ))
        return all(SENTINEL_SEQ in got.seqs(t) for t in producers)

    assert wait_until(all_sentinels, 10.0), "a legitimate producer's message did not arrive"
    time.sleep(0.3)
    for topic in INTRUDED:
        assert INTRUDER_SEQ not in got.seqs(topic), f"an intruder's {topic.value} reached its consumer"
        assert INTRUDER_SEQ not in everything.seqs(topic), f"an intruder's {topic.value} reached the runner"


def test_identity_cannot_eavesdrop_or_impersonate_a_token_or_heartbeat(sessions: Sessions) -> None:
    planner = sessions.bus("planner")
    overheard = Collector()
    planner.subscribe(Topic.WHEEL_CMD, overheard.push)  # not a consumer of wheel_cmd
    wildcard: list[str] = []
    planner.session.declare_subscriber("goalreach/**", lambda s: wildcard.append(str(s.key_expr)))
    # A token under another service's name, one under another robot's, and its own.
    planner.session.liveliness().declare_token("goalreach/r1/alive/actuator")
    planner.session.liveliness().declare_token("goalreach/r2/alive/planner")
    planner.declare_alive()
    robot = sessions.bus("robot")
    received = Collector()
    robot.subscribe(Topic.WHEEL_CMD, received.push)
    seen = AliveSet()
    sessions.bus("supervisor").watch_alive(seen.update)
    fleet = AliveSet()
    sessions.bus("mission").watch_alive(fleet.update, robot_id="*")
    pub = sessions.bus("actuator").publisher(Topic.WHEEL_CMD)
    assert put_until(pub, sample(Topic.WHEEL_CMD, SENTINEL_SEQ), lambda: len(received.items) >= 3)
    assert seen.wait_for("r1", {"planner"}, 5.0)
    # Heartbeats (which count as alive, shared/lossy.py) under another service's and robot's name.
    for _ in range(5):
        planner.session.put("goalreach/r1/heartbeat/actuator", b"1")
        planner.session.put("goalreach/r2/heartbeat/planner", b"1")
        time.sleep(0.05)
    time.sleep(0.3)
    assert overheard.seqs(Topic.WHEEL_CMD) == [], "the planner overheard wheel commands"
    # Its own session hands the planner's own puts (the heartbeats above) to its own subscriber, no router
    # involved; nothing else may reach it.
    foreign = [
        k for k in wildcard if k not in ("goalreach/r1/heartbeat/actuator", "goalreach/r2/heartbeat/planner")
    ]
    assert foreign == [], f"a goalreach/** subscriber got {foreign[:3]}"
    assert not seen.is_alive("r1", "actuator"), "the planner's token or beat passed for the actuator"
    assert not fleet.is_alive("r2", "planner"), "r1's planner passed for r2's"


STACK = ("robot", "localization", "planner", "actuator", "supervisor", "mission")
# Every stream the stack publishes at rest, each crossing the router under the ACL.
STREAMS = (
    Topic.WHEEL_STATE,
    Topic.WHEEL_CMD,
    Topic.CLOCK,
    Topic.TRUTH,
    Topic.POSE,
    Topic.REFERENCE,
    Topic.COMMAND,
    Topic.SUPERVISOR,
    Topic.TELEMETRY,
)


def test_up_secure_runs_the_stack_under_its_identities(deployment: Deployment, tmp_path: Path) -> None:
    """`goalreach up --secure DIR`: router and services over TLS, each service under its own identity."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    env = {
        **os.environ,
        "GOALREACH_LOG_LEVEL": "WARNING",
        "GOALREACH_STATE_DIR": str(tmp_path / "state"),
        "GOALREACH_HTTP_PORT": str(http_port),
        "GOALREACH_API_TOKEN": "test-token",
        "GOALREACH_DB_PATH": str(tmp_path / "mission.sqlite3"),
    }
    argv = [sys.executable, "-m", "services.cli", "up", "--secure", str(deployment.directory)]
    only = ["--only", ",".join(STACK), "--localization", "standin", "--listen", endpoint]
    proc = subprocess.Popen([*argv, *only], env=env)
    try:
        tls = "tls/" + endpoint.split("/", 1)[1]
        wait_port(*endpoint_host_port(tls), timeout_s=15.0)
        s = Sessions(deployment, tls)
        try:
            runner = s.bus("experiments")
            seen = AliveSet()
            runner.watch_alive(seen.update)
            got = Collector()
            for topic in STREAMS:
                runner.subscribe(topic, got.push)
            assert seen.wait_for("r1", set(STACK), 40.0), f"only {seen.services('r1')} came up over TLS"
            assert wait_until(lambda: all(got.seqs(t) for t in STREAMS), 15.0), (
                f"streams missing: {[t.value for t in STREAMS if not got.seqs(t)]}"
            )
            # The mission service is ready only once it has the supervisor's state: egress to it works.
            ready = wait_until(lambda: _http_ok(f"http://127.0.0.1:{http_port}/api/v1/ready"), 15.0)
            assert ready, "the mission service never saw the supervisor over TLS"
        finally:
            s.close()
        with pytest.raises(zenoh.ZError):
            # The same stack refuses plain tcp on its port.
            open_session(BusSettings(connect=[endpoint], connect_timeout_s=REFUSE_TIMEOUT_S)).__enter__()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as resp:
            return bool(resp.status == 200)
    except OSError:
        return False


def test_bench_tls_measures_both_routers() -> None:
    from services.deploy.bench import tls_cost

    r = tls_cost(pings=100, rounds=2)
    assert r["pings"] == 100
    for mode in ("plain", "secure"):
        assert 0 < r[mode]["median_ms"] <= r[mode]["p99_ms"] < 1000, r


def test_client_configs_reconnect_to_a_restarted_router_within_the_retry_cap(deployment: Deployment) -> None:
    """Every generated client config caps Zenoh's reconnection period at 1 s (its default backs off to 4 s),
    and ``shared.bus.zenoh_config`` keeps it. With the router killed for 3.5 s and started again, a
    planner's token (its session reconnecting by itself) is seen again by an observer within the cap plus a
    TLS handshake, not after Zenoh's 4 s back-off; the planner's session is never reopened by hand."""
    from shared.bus import RECONNECT_RETRY, zenoh_config

    for path in (deployment.directory / "identities").glob("*/zenoh.json5"):
        assert read_config(path)["connect"]["retry"] == RECONNECT_RETRY, path
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = BusSettings(
        config_file=deployment.client_config("planner", "r1"), connect=[endpoint], connect_timeout_s=10.0
    )
    assert json.loads(zenoh_config(settings).get_json("connect/retry")) == RECONNECT_RETRY
    argv = ["--config", str(deployment.router_config()), "--listen", endpoint, "--log-level", "WARNING"]
    group = ProcessGroup()
    try:
        router = group.start("router", service_argv("router", argv), os.environ)
        wait_port(*endpoint_host_port(endpoint), timeout_s=15.0)
        with ExitStack() as stack:
            planner = stack.enter_context(open_session(settings))
            token = planner.liveliness().declare_token("goalreach/r1/alive/planner")
            stack.callback(token.undeclare)
            watcher_settings = BusSettings(
                config_file=deployment.client_config("experiments"),
                connect=[endpoint],
                connect_timeout_s=10.0,
            )
            watcher_conf = zenoh_config(watcher_settings)
            # The watcher itself retries every 50 ms, so that it times the planner's return, not its own.
            watcher_conf.insert_json5(
                "connect/retry",
                json.dumps({"period_init_ms": 50, "period_max_ms": 50, "period_increase_factor": 1}),
            )
            watcher = zenoh.open(watcher_conf)
            stack.callback(watcher.close)
            alive = AliveSet()
            events: list[tuple[float, bool]] = []

            def on_alive(_robot: str, service: str, up: bool) -> None:
                if service == "planner":
                    events.append((time.monotonic(), up))
                alive.update("r1", service, up)

            Bus(watcher, "r1", "experiments").watch_alive(on_alive)
            assert alive.wait_for("r1", {"planner"}, 10.0), "the planner's token was never seen"
            router.kill()
            router.wait()
            time.sleep(3.5)
            group.start("router", service_argv("router", argv), os.environ)
            wait_port(*endpoint_host_port(endpoint), timeout_s=15.0)
            listening = time.monotonic()
            assert wait_until(lambda: any(up and t >= listening - 0.2 for t, up in events), 10.0), events
            back_s = min(t for t, up in events if up and t >= listening - 0.2) - listening
            assert back_s < 2.5, f"the planner came back {back_s:.2f} s after the router listened again"
    finally:
        group.stop()
