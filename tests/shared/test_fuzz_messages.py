"""Property-based fuzzing (hypothesis) of every bus message model and of the services' handlers.

1. Any payload on any topic either decodes into its model or raises :class:`MessageError`: never another
   exception, never a model that breaks the contract (non-finite numbers, coordinates beyond the world).
2. Any message that does decode, fed to the supervisor, actuator, planner and localization nodes, is
   handled without an exception reaching the callback gate: a weird but valid input is not a crash.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.actuator.core import ActuatorCore
from services.actuator.ffmap import ARTIFACTS, load_maps
from services.actuator.node import ActuatorNode
from services.localization.core import PoseStandin
from services.localization.node import LocalizationNode
from services.planner.node import PlannerNode
from services.planner.policy import DEFAULT_PLANNER_PROFILE, PlannerCore, find_shipped_table, load_policy
from services.supervisor.core import Supervisor
from services.supervisor.node import SupervisorNode
from shared.bus import Bus, Received, open_session
from shared.keys import Topic
from shared.messages import TOPIC_MODELS, WORLD_LIMIT_M, MessageError, decode
from shared.params import load_params
from shared.settings import BusSettings, Settings

VALID: dict[Topic, dict[str, Any]] = {
    Topic.WHEEL_STATE: {"stamp_s": 0.01, "wheel_speed_mps": [0.1, 0.1, 0.1, 0.1], "epoch": 3},
    Topic.WHEEL_CMD: {"stamp_s": 0.01, "u": [0.01, 0.02, 0.01, 0.02]},
    Topic.CLOCK: {"stamp_s": 0.05, "epoch": 3},
    Topic.TRUTH: {"stamp_s": 0.05, "x_m": 1.0, "y_m": 2.0, "theta_rad": 0.1, "v_mps": 0.2, "omega_radps": 0},
    Topic.POSE: {"stamp_s": 0.05, "x_m": 1.0, "y_m": 2.0, "theta_rad": 0.1, "tracking": "OK", "resets": 0},
    Topic.REFERENCE: {"stamp_s": 0.05, "v_mps": 0.2, "omega_radps": 0.01, "mission_id": "m", "goal_index": 0},
    Topic.COMMAND: {"stamp_s": 0.05, "v_mps": 0.2, "omega_radps": 0.0, "E_m": 1.0, "O_m": 5.0},
    Topic.MISSION_GOAL: {"stamp_s": 0.0, "mission_id": "m", "goals": [{"x": 3.0, "y": 4.0}]},
    Topic.MISSION_CONTROL: {"stamp_s": 0.0, "mission_id": "m", "op": "acknowledge"},
    Topic.ACTIVE_GOAL: {"stamp_s": 0.0, "active": True, "mission_id": "m", "goal_index": 0, "x_m": 3.0},
    Topic.SUPERVISOR: {"stamp_s": 0.0, "mode": "RUN", "reason": "rho_ok", "rho": 0.1, "E_m": 0.1, "O_m": 1.0},
    Topic.TRANSITION: {"stamp_s": 0.0, "from_mode": "RUN", "to_mode": "BRAKE", "reason": "pose_jump"},
    Topic.GOAL_EVENT: {
        "stamp_s": 0.0,
        "goal_index": 0,
        "goal": {"x": 1, "y": 1},
        "final": {"x": 1, "y": 1},
        "error_m": 0.0,
    },
    Topic.FAULT: {"stamp_s": 0.0, "fault_id": "f", "kind": "pose_jump"},
    Topic.FAULT_EVENT: {
        "stamp_s": 0,
        "fault_id": "f",
        "kind": "pose_jump",
        "action": "armed",
        "service": "s",
    },
    Topic.TELEMETRY: {
        "stamp_s": 0.0,
        "v_ref_mps": 0,
        "omega_ref_radps": 0,
        "v_meas_mps": 0,
        "omega_meas_radps": 0,
        "wheel_speed_mps": [0, 0, 0, 0],
        "u": [0, 0, 0, 0],
        "chi_hat": [0, 0, 0, 0],
    },
}

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1e6, -1e6, 1e4, 1e308, 5e-324, 2**63]),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=80))
JSON = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
    max_leaves=20,
)


@st.composite
def mutated(draw: st.DrawFn, topic: Topic) -> dict[str, Any]:
    """A valid example of ``topic`` with some fields replaced, removed or added."""
    base = dict(VALID[topic])
    for name in draw(st.lists(st.sampled_from(sorted(base)), max_size=3, unique=True)):
        action = draw(st.sampled_from(["replace", "replace", "drop"]))
        if action == "drop":
            base.pop(name)
        else:
            base[name] = draw(st.one_of(NUMBERS, JSON))
    if draw(st.booleans()) and draw(st.integers(0, 9)) == 0:
        base[draw(st.text(min_size=1, max_size=8))] = draw(SCALARS)
    return base


def test_every_topic_has_a_valid_example() -> None:
    assert set(VALID) == set(TOPIC_MODELS)
    for topic, data in VALID.items():
        decode(TOPIC_MODELS[topic], json.dumps(data).encode())


def _finite_and_bounded(value: Any) -> None:
    if isinstance(value, float):
        assert math.isfinite(value)
    elif isinstance(value, dict):
        for k, v in value.items():
            if k in ("x_m", "y_m", "x", "y") and isinstance(v, float):
                assert abs(v) <= WORLD_LIMIT_M
            _finite_and_bounded(v)
    elif isinstance(value, list):
        for v in value:
            _finite_and_bounded(v)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(topic=st.sampled_from(sorted(TOPIC_MODELS)), data=st.data())
def test_any_payload_decodes_or_raises_message_error(topic: Topic, data: st.DataObject) -> None:
    payload = data.draw(st.one_of(mutated(topic), JSON))
    raw = json.dumps(payload, allow_nan=True).encode() if data.draw(st.booleans()) else data.draw(st.binary())
    try:
        msg = decode(TOPIC_MODELS[topic], raw)
    except MessageError:
        return
    _finite_and_bounded(msg.model_dump())


@pytest.fixture(scope="module")
def nodes():
    """The four nodes that sit in the control loop, each on a private in-process session."""
    params = load_params("paper")
    planner_params = load_params(DEFAULT_PLANNER_PROFILE)
    s = Settings(localization="standin")
    with open_session(BusSettings(mode="peer", connect=[])) as session:
        built = {
            "supervisor": SupervisorNode(Bus(session, "r1", "supervisor"), s, Supervisor(params.supervisor)),
            "actuator": ActuatorNode(
                Bus(session, "r1", "actuator"), s, ActuatorCore(params, load_maps(ARTIFACTS))
            ),
            "planner": PlannerNode(
                Bus(session, "r1", "planner"),
                s,
                PlannerCore(load_policy(planner_params, find_shipped_table(planner_params))),
            ),
            "localization": LocalizationNode(
                Bus(session, "r1", "localization"), s, standin=PoseStandin(params.localization, 0)
            ),
        }
        yield built


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_valid_messages_never_make_a_handler_raise(nodes, data: st.DataObject) -> None:
    topic = data.draw(st.sampled_from(sorted(VALID)))
    try:
        msg = decode(TOPIC_MODELS[topic], json.dumps(data.draw(mutated(topic))).encode())
    except MessageError:
        return
    item = Received(topic, "r1", msg)
    for name, node in nodes.items():
        gate = node._gate
        before = gate.errors
        handler = node._receive if name == "planner" else node.handle
        gate.wrap(handler)(item)
        assert gate.errors == before, f"{name} raised on {topic.value}: {msg!r}"
