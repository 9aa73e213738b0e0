"""Key expressions, settings from the environment, parameter profiles and geometry helpers."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from shared.bus import zenoh_config
from shared.geometry import (
    body_to_sides,
    heading_error,
    safety_circle,
    sat,
    sides_to_body,
    wrap_pi,
    wrap_pi_array,
)
from shared.keys import Topic, alive_key, alive_pattern, key, parse_alive_key, parse_key
from shared.params import PROFILE_DIR, Params, ParamsError, load_params
from shared.settings import BusSettings, Settings, SettingsError


def test_keys_follow_the_contract() -> None:
    assert key("r1", Topic.POSE) == "goalreach/r1/pose"
    assert alive_key("r1", "planner") == "goalreach/r1/alive/planner"
    assert alive_pattern() == "goalreach/*/alive/*"
    assert parse_key("goalreach/r7/wheel_state") == ("r7", "wheel_state")
    assert parse_alive_key("goalreach/r7/alive/robot") == ("r7", "robot")
    for bad in ("r/1", "", "a*b", "x" * 65):
        with pytest.raises(ValueError, match="robot id"):
            key(bad, Topic.POSE)
    with pytest.raises(ValueError):
        parse_alive_key("goalreach/r1/pose")


def test_settings_round_trip_through_the_environment() -> None:
    env = {
        "GOALREACH_ROBOT_ID": "r9",
        "GOALREACH_ZENOH_MODE": "peer",
        "GOALREACH_ZENOH_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447",
        "GOALREACH_CLOCK": "lockstep",
        "GOALREACH_SPEED": "4",
        "GOALREACH_ZENOH_MULTICAST": "no",
        "GOALREACH_TERRAIN": "soft",
        "GOALREACH_LOG_LEVEL": "debug",
    }
    s = Settings.from_env(env)
    assert s.robot_id == "r9" and s.bus.mode == "peer" and s.clock.mode == "lockstep"
    assert s.bus.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert s.clock.speed == 4.0 and not s.bus.multicast_scouting and s.terrain == "soft"
    assert Settings.from_env(s.to_env()) == s
    assert Settings.from_env({}) == Settings()


@pytest.mark.parametrize(
    ("name", "value", "field"),
    [
        ("GOALREACH_ZENOH_MODE", "satellite", "bus.mode"),
        ("GOALREACH_SPEED", "-1", "clock.speed"),
        ("GOALREACH_ROBOT_ID", "r 1", "robot_id"),
        ("GOALREACH_TERRAIN", "ice", "terrain"),
    ],
)
def test_bad_settings_say_which_setting(name: str, value: str, field: str) -> None:
    with pytest.raises(SettingsError, match=field.split(".")[-1]):
        Settings.from_env({name: value})
    with pytest.raises(SettingsError, match="true or false"):
        Settings.from_env({"GOALREACH_ZENOH_MULTICAST": "maybe"})


def test_zenoh_config_turns_multicast_off_and_sets_endpoints() -> None:
    conf = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"]))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert "tcp/127.0.0.1:7999" in conf.get_json("connect/endpoints")
    peer = zenoh_config(BusSettings(mode="peer", connect=["tcp/127.0.0.1:7999"]))
    assert "127.0.0.1" in peer.get_json("listen/endpoints")


def test_zenoh_config_queues_a_burst_of_frames_unless_a_config_file_says_otherwise(tmp_path) -> None:
    # Zenoh's default (2 batches) dropped a burst of poses after a process stall (shared/bus.py).
    conf = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"]))
    assert json.loads(conf.get_json("transport/link/tx/queue/size/data")) == 16
    own = tmp_path / "zenoh.json5"
    own.write_text('{"transport": {"link": {"tx": {"queue": {"size": {"data": 4}}}}}}')
    mine = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"], config_file=own))
    assert json.loads(mine.get_json("transport/link/tx/queue/size/data")) == 4


def test_zenoh_config_redials_a_lost_router_quickly_unless_a_config_file_says_otherwise(tmp_path) -> None:
    # Zenoh's default back-off (1, 2, 4 s) brought sessions back 3.75 s after a router restart.
    conf = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"]))
    assert json.loads(conf.get_json("connect/retry")) == {
        "period_init_ms": 250,
        "period_max_ms": 1000,
        "period_increase_factor": 2.0,
    }
    own = tmp_path / "zenoh.json5"
    own.write_text('{"connect": {"retry": {"period_init_ms": 2000}}}')
    mine = zenoh_config(BusSettings(mode="client", connect=["tcp/127.0.0.1:7999"], config_file=own))
    assert json.loads(mine.get_json("connect/retry"))["period_init_ms"] == 2000


def test_paper_profile_file_equals_the_typed_defaults() -> None:
    assert load_params("paper") == Params()
    raw = tomllib.loads((PROFILE_DIR / "paper.toml").read_text())
    assert raw["supervisor"]["rho_warn"] == 0.85 and raw["planner"]["n_theta"] == 24
    assert raw["dnn"]["hidden_sizes"] == [320, 210, 105] and raw["rac"]["gamma"] == 0.01


def test_every_shipped_profile_loads() -> None:
    for path in PROFILE_DIR.glob("*.toml"):
        assert load_params(path.stem).name == path.stem


def test_profile_errors_are_clear(tmp_path) -> None:
    with pytest.raises(ParamsError, match="not found"):
        load_params("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[rac]\nepsilon = -1\n")
    with pytest.raises(ParamsError, match="rac.epsilon"):
        load_params(str(bad))
    bad.write_text("[rac]\nepsilonn = 1\n")
    with pytest.raises(ParamsError, match="epsilonn"):
        load_params(str(bad))
    bad.write_text("[dnn]\ntrain_ratio = 0.5\n")
    with pytest.raises(ParamsError, match="sum to 1"):
        load_params(str(bad))
    good = tmp_path / "mine.toml"
    good.write_text("[supervisor]\nzeta_m = 3.0\n")
    p = load_params(str(good))
    assert p.supervisor.zeta_m == 3.0 and p.supervisor.rho_warn == 0.85 and p.name == "mine"


def test_wrap_pi_maps_to_the_half_open_interval() -> None:
    for a in np.linspace(-20, 20, 2001):
        w = wrap_pi(float(a))
        assert -math.pi <= w < math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9) and math.isclose(
            math.sin(w), math.sin(a), abs_tol=1e-9
        )
    assert wrap_pi(math.pi) == -math.pi
    arr = wrap_pi_array(np.array([math.pi, -math.pi, 3 * math.pi, 0.5]))
    np.testing.assert_allclose(arr, [-math.pi, -math.pi, -math.pi, 0.5])


def test_sat_and_side_speed_conversions() -> None:
    assert sat(2.0, -1.0, 1.0) == 1.0 and sat(-2.0, -1.0, 1.0) == -1.0 and sat(0.3, -1, 1) == 0.3
    with pytest.raises(ValueError):
        sat(0.0, 1.0, -1.0)
    for v, w in [(0.2, 0.0), (0.0, 0.15), (0.25, -0.1)]:
        left, right = body_to_sides(v, w, 1.8)
        assert sides_to_body(left, right, 1.8) == pytest.approx((v, w))
    assert heading_error(0, 0, 0, 0, 1) == pytest.approx(math.pi / 2)
    assert heading_error(0, 0, math.pi / 2, 1, 0) == pytest.approx(-math.pi / 2)


def test_safety_circle_contains_start_and_goal() -> None:
    cx, cy, radius = safety_circle(0.0, 0.0, -3.0, 6.0, 2.0)
    assert (cx, cy) == (-1.5, 3.0)
    assert radius == pytest.approx(2.0 + math.hypot(3, 6) / 2)
