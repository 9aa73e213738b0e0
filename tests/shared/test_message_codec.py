"""The bus's encoder and decoder call the models' serializer and validator directly: they must give exactly
what ``model_dump_json`` and ``model_validate_json`` give, byte for byte and error for error, on every
topic's model (property-based, seeded)."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from shared.keys import Topic
from shared.messages import TOPIC_MODELS, MessageError, WheelCmd, decode, encode
from tests.shared.test_fuzz_messages import VALID

FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-2.0, max_value=2.0),
    st.sampled_from([0.0, -0.0, 1e-5, 1e-7, 1.0, -1.0, 1.0000000000000002, 1e300, 5e-324]),
)
FOURS = st.lists(FLOATS, min_size=3, max_size=5)


def _vary(draw: st.DrawFn, value: Any) -> Any:
    """``value`` with its numbers redrawn (lists of four stay near four), so most variants are valid and
    some are not."""
    if isinstance(value, bool) or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return draw(FLOATS) if draw(st.booleans()) else value
    if isinstance(value, list):
        if value and all(isinstance(x, float) for x in value):
            return draw(FOURS)
        return [_vary(draw, x) for x in value]
    if isinstance(value, dict):
        return {k: _vary(draw, v) for k, v in value.items()}
    return value


@st.composite
def payloads(draw: st.DrawFn) -> tuple[Topic, bytes]:
    topic = draw(st.sampled_from(sorted(VALID, key=lambda t: t.value)))
    data = _vary(draw, dict(VALID[topic]))
    if topic == Topic.WHEEL_CMD and draw(st.booleans()):
        data["telemetry"] = {
            name: draw(FOURS) for name in ("v_d_mps", "e_mps", "u_ff", "u_fb", "chi_hat")
        } | {"barrier_saturated": draw(st.booleans())}
    return topic, json.dumps(data, allow_nan=True).encode()


@settings(max_examples=600, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(payloads())
def test_decode_and_encode_agree_with_the_models_own_json(case: tuple[Topic, bytes]) -> None:
    topic, payload = case
    model = TOPIC_MODELS[topic]
    try:
        want = model.model_validate_json(payload)
    except ValidationError:
        with pytest.raises(MessageError):
            decode(model, payload)
        return
    got = decode(model, payload)
    assert got == want and type(got) is model
    assert encode(got) == want.model_dump_json().encode(), f"{topic.value}: other bytes on the wire"


def test_wheel_cmd_range_check_refuses_what_it_refused() -> None:
    """The [-1, 1] check on the extremes refuses exactly the commands the per-element check refused."""
    values = [-1.0000000000000002, -1.0, -0.5, -0.0, 0.0, 0.5, 1.0, 1.0000000000000002, 3.0, -3.0]
    for a in values:
        for b in values:
            u = [a, 0.0, b, 0.25]
            old_refuses = any(abs(x) > 1.0 for x in u)
            try:
                WheelCmd(stamp_s=0.0, u=u)
                refused = False
            except ValidationError:
                refused = True
            assert refused == old_refuses, f"u = {u}"
    for bad in (math.nan, math.inf):
        with pytest.raises(ValidationError):
            WheelCmd(stamp_s=0.0, u=[bad, 0.0, 0.0, 0.0])
