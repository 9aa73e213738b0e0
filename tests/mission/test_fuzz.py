"""Property-based fuzzing of the mission API's request schemas and handlers with hypothesis.

The real app, bridge and database run in-process over a stub bus (tests/mission/stub.py), with the
supervisor, localization and robot marked alive so that valid requests reach the handlers' logic. Whatever
the body (arbitrary JSON, mission- and fault-shaped objects with NaN, infinities, huge or out-of-area numbers,
unknown fields, raw bytes that are not JSON), every answer is a 2xx or 4xx: never a 5xx.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.testclient import TestClient

from tests.mission.conftest import AUTH
from tests.mission.stub import stub_app

POSTS = (
    "/api/v1/missions",
    "/api/v1/faults",
    "/api/v1/supervisor/acknowledge",
    "/api/v1/missions/m-x/cancel",
)
FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([0, -0.0, 1e4, 1e4 + 1, 1000.0, 1000.0001, 1e308, -1e308, 5e-324]),
)
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))
any_json = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=20,
)
point = st.fixed_dictionaries({"x": numbers, "y": numbers}, optional={"on_failure": scalars, "z": scalars})
fault = st.fixed_dictionaries(
    {"kind": st.sampled_from(["pose_jump", "pose_noise", "wheel_stuck", "clear", "bogus"])},
    optional={
        "wheel": st.one_of(st.integers(-2, 5), scalars),
        "magnitude": numbers,
        "duration_s": numbers,
        "trigger": st.one_of(
            st.fixed_dictionaries({"type": st.sampled_from(["now", "at_goal", "after", "at_time", "x"])}),
            st.fixed_dictionaries({"type": st.just("at_goal"), "at_goal_index": numbers}),
            st.fixed_dictionaries({"type": st.just("after"), "after_s": numbers}),
            any_json,
        ),
        "mission_id": scalars,
        "extra": scalars,
    },
)
mission = st.fixed_dictionaries(
    {"goals": st.lists(point, max_size=4)},
    optional={
        "safe_site": point,
        "goal_tol_m": numbers,
        "on_failure": st.sampled_from(["safe_return", "hold", "explode"]),
        "name": st.text(max_size=80),
        "faults": st.lists(fault, max_size=3),
        "unknown": any_json,
    },
)


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    app, _bridge, _bus = stub_app()
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def _dumps(body: object) -> bytes:
    # allow_nan: send NaN and Infinity literally, as a hostile client would; Python's parser accepts them.
    return json.dumps(body, allow_nan=True).encode()


def _check(r, what: object) -> None:
    assert r.status_code < 500, f"{r.status_code} for {what!r}: {r.text[:300]}"
    if r.status_code == 422:
        assert isinstance(r.json()["message"], str) and r.json()["message"]


@FUZZ
@given(body=mission)
def test_fuzzed_missions_get_4xx_or_201_never_5xx(client, body) -> None:
    r = client.post(
        "/api/v1/missions", content=_dumps(body), headers={**AUTH, "Content-Type": "application/json"}
    )
    _check(r, body)
    if r.status_code == 201:
        goals = [*body["goals"], body.get("safe_site", {"x": 0, "y": 0})]
        assert all(math.isfinite(g["x"]) and abs(g["x"]) <= 1000.0 for g in goals), "inside the mission area"
        client.post(f"/api/v1/missions/{r.json()['id']}/cancel", headers=AUTH)


@FUZZ
@given(body=fault)
def test_fuzzed_faults_get_4xx_or_201_never_5xx(client, body) -> None:
    r = client.post(
        "/api/v1/faults", content=_dumps(body), headers={**AUTH, "Content-Type": "application/json"}
    )
    _check(r, body)


@FUZZ
@given(path=st.sampled_from(POSTS), body=any_json)
def test_arbitrary_json_on_every_mutating_endpoint_gets_4xx_never_5xx(client, path, body) -> None:
    r = client.post(path, content=_dumps(body), headers={**AUTH, "Content-Type": "application/json"})
    _check(r, (path, body))


@FUZZ
@given(
    path=st.sampled_from(POSTS),
    raw=st.one_of(
        st.binary(max_size=200),
        st.sampled_from(
            [
                b"{",
                b'{"goals": [{"x": 1e999999, "y": 0}]}',
                b'{"goals": [{"x": ' + b"9" * 5000 + b', "y": 0}]}',
                b"[" * 5000 + b"]" * 5000,
                b'{"goals": [{"x": NaN, "y": -Infinity}]}',
                b"\xff\xfe",
                b"null",
            ]
        ),
    ),
)
def test_malformed_bodies_get_4xx_never_5xx(client, path, raw) -> None:
    r = client.post(path, content=raw, headers={**AUTH, "Content-Type": "application/json"})
    _check(r, (path, raw[:60]))


def test_goals_outside_the_mission_area_get_a_clear_422_and_nothing_is_stored(client) -> None:
    before = client.get("/api/v1/missions").json()["count"]
    for body, loc in (
        ({"goals": [{"x": 0.0, "y": 1.0}, {"x": 1000.5, "y": 0.0}]}, ["body", "goals", 1, "x"]),
        (
            {"goals": [{"x": 0.0, "y": 1.0}], "safe_site": {"x": 0.0, "y": -2000.0}},
            ["body", "safe_site", "y"],
        ),
    ):
        r = client.post("/api/v1/missions", json=body, headers=AUTH)
        assert r.status_code == 422, r.text
        err = r.json()["detail"][0]
        assert err["type"] == "outside_mission_area" and err["loc"] == loc, err
        assert "GOALREACH_MISSION_AREA_M" in r.json()["message"]
    assert client.get("/api/v1/missions").json()["count"] == before
    ok = client.post("/api/v1/missions", json={"goals": [{"x": -1000.0, "y": 1000.0}]}, headers=AUTH)
    assert ok.status_code == 201, ok.text
    client.post(f"/api/v1/missions/{ok.json()['id']}/cancel", headers=AUTH)
