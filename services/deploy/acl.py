"""Who may put and who may receive each key of the bus contract, and the Zenoh access control derived from it.

:data:`CONTRACT` is the one table (BRIEF section 3, issue 14): for every :class:`~shared.keys.Topic`, the
services that produce it and those that consume it. The router's ``access_control`` section is computed
from it by :func:`access_control`, never written by hand, so that a topic added to ``shared/keys.py``
without a line here fails the contract test instead of silently becoming world-writable or unreachable.

Identities: each per-robot service of each robot is its own identity ``<service>.<robot_id>`` (a leaked
planner credential of robot r1 cannot touch robot r2); the fleet-wide services (the mission service and the
experiment runner used by tests and benches) are one identity each, for every robot of the deployment. An
identity is matched by its user name (usrpwd authentication) *and* its client certificate's common name
(mutual TLS); both must agree, so a password without the key, or a key without the password, is nobody.

The policy is default-deny, in both directions of the router:

* ingress (the identity sends to the router): ``put`` only on the keys it produces, ``declare_subscriber``
  only on the keys it consumes, a liveliness token only under its own name, a liveliness subscriber only
  on its robots' tokens, and the heartbeats of lossy links (:mod:`shared.lossy`): puts on its own
  ``goalreach/<id>/heartbeat/<service>``, a subscriber on its robots' heartbeats;
* egress (the router forwards to the identity): ``put`` only of the keys it consumes, subscriber
  declarations only on the keys it produces (without them a client's publisher believes nobody listens
  and sends nothing: measured), liveliness tokens of its robots.

Nothing else is allowed: no queries, queryables, replies or deletes (goalreach uses none), and no
``liveliness_query`` (a ``history=True`` liveliness subscriber gets the present tokens without one in
Zenoh 1.10: measured by removing each rule in turn, see the README's security section).

Zenoh matches a rule only when the rule's key expression includes the message's key (RFC "Key-Expression
Matching"), so a subscriber on ``goalreach/*/pose`` is refused unless a rule names exactly that pattern:
fleet identities get ``goalreach/*/alive/*`` for the mission service's fleet-wide liveliness watch.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from services.launcher import ROBOT_SERVICES  # services that run once per robot, in start order
from shared.keys import PREFIX, Topic, alive_key, check_id, heartbeat_key, key

# Services that serve every robot of the deployment. "experiments" is the experiment runner and the test
# harness: it injects missions and faults like the mission service and observes every stream.
FLEET_SERVICES = ("mission", "experiments")
SERVICES = ROBOT_SERVICES + FLEET_SERVICES


@dataclass(frozen=True)
class Flow:
    """The producers and consumers of one topic."""

    producers: frozenset[str]
    consumers: frozenset[str]


def _flow(producers: Iterable[str], consumers: Iterable[str]) -> Flow:
    # The experiment runner observes every stream (it measures the stack from outside).
    return Flow(frozenset(producers), frozenset(consumers) | {"experiments"})


CONTRACT: dict[Topic, Flow] = {
    Topic.WHEEL_STATE: _flow({"robot"}, {"actuator"}),
    Topic.CLOCK: _flow({"robot"}, {"supervisor"}),
    Topic.WHEEL_CMD: _flow({"actuator"}, {"robot"}),
    Topic.TRUTH: _flow({"robot"}, {"localization", "camera"}),
    Topic.STEREO: _flow({"camera"}, {"localization"}),
    Topic.CAMERA_PREVIEW: _flow({"camera"}, {"mission"}),
    Topic.POSE: _flow({"localization"}, {"planner", "supervisor", "mission"}),
    Topic.REFERENCE: _flow({"planner"}, {"supervisor", "mission"}),
    Topic.COMMAND: _flow({"supervisor"}, {"actuator", "mission"}),
    Topic.MISSION_GOAL: _flow({"mission", "experiments"}, {"supervisor"}),
    Topic.MISSION_CONTROL: _flow({"mission", "experiments"}, {"supervisor"}),
    Topic.ACTIVE_GOAL: _flow({"supervisor"}, {"planner"}),
    Topic.SUPERVISOR: _flow({"supervisor"}, {"planner", "mission"}),
    Topic.TRANSITION: _flow({"supervisor"}, {"mission"}),
    Topic.GOAL_EVENT: _flow(
        {"planner", "supervisor"}, {"supervisor", "mission", "robot", "localization", "camera"}
    ),
    Topic.FAULT: _flow({"mission", "experiments"}, {"robot", "localization", "camera"}),
    Topic.FAULT_EVENT: _flow({"robot", "localization", "camera"}, {"mission"}),
    Topic.TELEMETRY: _flow({"actuator"}, {"mission"}),
}

# Round-trip probes (``Bus.serve_ping``): the robot echoes ``diag/ping/robot`` on ``diag/pong/robot``; only
# the experiment runner (benches, the distribution test) may probe it.
PING_SERVERS = frozenset({"robot"})
PINGERS = frozenset({"experiments"})

ALLOW = "allow"
INGRESS = "ingress"
EGRESS = "egress"


class ContractError(ValueError):
    """The contract table does not cover the topics of shared/keys.py, or names an unknown service."""


def check_contract(contract: dict[Topic, Flow] = CONTRACT) -> None:
    """Every topic has at least one producer and one consumer, all of them known services."""
    missing = [t.value for t in Topic if t not in contract]
    if missing:
        raise ContractError(f"topics without producers/consumers in the contract: {', '.join(missing)}")
    for topic, flow in contract.items():
        unknown = (flow.producers | flow.consumers) - set(SERVICES)
        if unknown:
            raise ContractError(f"{topic.value}: unknown services {sorted(unknown)}")
        if not flow.producers or not flow.consumers:
            raise ContractError(f"{topic.value}: needs at least one producer and one consumer")


def identity(service: str, robot_id: str | None = None) -> str:
    """The identity (user name and certificate common name) of a service: ``planner.r1``, ``mission``."""
    if service in FLEET_SERVICES:
        return service
    if service not in ROBOT_SERVICES:
        raise ContractError(f"unknown service {service!r} (known: {', '.join(SERVICES)})")
    if robot_id is None:
        raise ContractError(f"{service} runs once per robot: give the robot id")
    return f"{service}.{check_id(robot_id, 'robot id')}"


def identities(robots: Sequence[str]) -> list[tuple[str, str | None]]:
    """``(service, robot_id)`` of every identity of a deployment; ``robot_id`` is None for fleet services."""
    out: list[tuple[str, str | None]] = [(s, r) for r in robots for s in ROBOT_SERVICES]
    return out + [(s, None) for s in FLEET_SERVICES]


def produces(service: str, contract: dict[Topic, Flow] = CONTRACT) -> list[Topic]:
    return [t for t, f in contract.items() if service in f.producers]


def consumes(service: str, contract: dict[Topic, Flow] = CONTRACT) -> list[Topic]:
    return [t for t, f in contract.items() if service in f.consumers]


def _diag(robot_id: str, direction: str, server: str) -> str:
    return f"{PREFIX}/{robot_id}/diag/{direction}/{server}"


@dataclass(frozen=True)
class Grants:
    """The key expressions one identity may use, per Zenoh message kind and flow."""

    put_in: list[str]
    put_out: list[str]
    sub_in: list[str]
    sub_out: list[str]
    token_in: list[str]
    alive_watch: list[str]
    beat_in: list[str]  # heartbeats over lossy links (shared/lossy.py): its own
    beat_watch: list[str]  # and where it watches tokens


def grants(
    service: str, robot_id: str | None, robots: Sequence[str], contract: dict[Topic, Flow] = CONTRACT
) -> Grants:
    """What identity ``(service, robot_id)`` may do in a deployment of ``robots``."""
    mine = list(robots) if robot_id is None else [robot_id]
    put_in = [key(r, t) for r in mine for t in produces(service, contract)]
    sub_in = [key(r, t) for r in mine for t in consumes(service, contract)]
    if service in PING_SERVERS:
        put_in += [_diag(r, "pong", service) for r in mine]
        sub_in += [_diag(r, "ping", service) for r in mine]
    if service in PINGERS:
        put_in += [_diag(r, "ping", s) for r in mine for s in sorted(PING_SERVERS)]
        sub_in += [_diag(r, "pong", s) for r in mine for s in sorted(PING_SERVERS)]
    alive_watch = [f"{PREFIX}/{r}/alive/*" for r in mine]
    if robot_id is None:
        # The mission service watches every robot's tokens with one subscriber on goalreach/*/alive/*.
        alive_watch.append(f"{PREFIX}/*/alive/*")
    return Grants(
        put_in=put_in,
        # What the router may deliver is exactly what the identity may subscribe to, and the subscriber
        # declarations it may forward to the identity are those of the keys the identity produces.
        put_out=list(sub_in),
        sub_in=sub_in,
        sub_out=list(put_in),
        token_in=[alive_key(r, service) for r in mine],
        alive_watch=alive_watch,
        beat_in=[heartbeat_key(r, service) for r in mine],
        beat_watch=[w.replace("/alive/", "/heartbeat/") for w in alive_watch],
    )


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": ALLOW, "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def access_control(robots: Sequence[str], contract: dict[Topic, Flow] = CONTRACT) -> dict[str, Any]:
    """The router's ``access_control`` section for a deployment of ``robots`` (default deny)."""
    check_contract(contract)
    if not robots:
        raise ContractError("a deployment needs at least one robot id")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for service, robot_id in identities(robots):
        who = identity(service, robot_id)
        g = grants(service, robot_id, robots, contract)
        mine: list[dict[str, Any]] = []
        if g.put_in:
            mine.append(_rule(f"{who}: put", INGRESS, ["put"], g.put_in))
            mine.append(_rule(f"{who}: subscribers to its keys", EGRESS, ["declare_subscriber"], g.sub_out))
        if g.sub_in:
            mine.append(_rule(f"{who}: subscribe", INGRESS, ["declare_subscriber"], g.sub_in))
            mine.append(_rule(f"{who}: receive", EGRESS, ["put"], g.put_out))
        mine.append(_rule(f"{who}: own token", INGRESS, ["liveliness_token"], g.token_in))
        mine.append(_rule(f"{who}: watch tokens", INGRESS, ["declare_liveliness_subscriber"], g.alive_watch))
        mine.append(_rule(f"{who}: see tokens", EGRESS, ["liveliness_token"], g.alive_watch))
        # Heartbeats (shared/lossy.py): puts on the identity's own token key only, heard where its tokens
        # are watched; on TLS links none is sent, the watch is declared all the same.
        mine.append(_rule(f"{who}: own heartbeat", INGRESS, ["put"], g.beat_in))
        mine.append(_rule(f"{who}: heartbeat watchers", EGRESS, ["declare_subscriber"], g.beat_in))
        mine.append(_rule(f"{who}: watch heartbeats", INGRESS, ["declare_subscriber"], g.beat_watch))
        mine.append(_rule(f"{who}: hear heartbeats", EGRESS, ["put"], g.beat_watch))
        rules += mine
        # Both must match (Zenoh takes the Cartesian product of the lists: items across lists are AND).
        subjects.append({"id": who, "usernames": [who], "cert_common_names": [who]})
        policies.append({"id": who, "rules": [r["id"] for r in mine], "subjects": [who]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
