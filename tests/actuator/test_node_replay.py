"""The actuator's whole message path, replayed: samples through the bus's intake and decoding, the node, the
guard and the law, to the encoded wheel commands and telemetry, on an in-process stand-in for a Zenoh
session. A seeded sequence (commands on the planner's lattice, a stale gap, a Brake, a robot watchdog trip, a
robot restart, malformed and hostile samples) must give exactly what the code gave when the reference was
recorded (``node_replay_reference.json``): the same JSON on the wire, the same drops. It pins the control
output bit for bit, so a change made for speed cannot change what the robot is told.

Regenerate the reference only for a change meant to alter the output:
``python -m tests.actuator.test_node_replay``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import random
import struct
import zlib
from pathlib import Path
from typing import Any

import zenoh

from services.actuator.core import ActuatorCore
from services.actuator.ffmap import load_maps
from services.actuator.node import ActuatorNode
from shared.bus import Bus, Recorder
from shared.keys import Topic, key
from shared.params import load_params
from shared.settings import Settings
from shared.stamps import StampGuard

REFERENCE = Path(__file__).with_name("node_replay_reference.json")
ORIGIN = struct.Struct("<BIQQ")
N_TICKS = 1200
SEED = 11
BLOCK = 100  # wheel states per digest block: a mismatch says roughly when it began


class _Entity:
    def __init__(self, key_expr: str) -> None:
        self.key_expr = zenoh.KeyExpr(key_expr)

    def undeclare(self) -> None:
        """Nothing was declared."""


class _Publisher(_Entity):
    def __init__(self, session: FakeSession, key_expr: str) -> None:
        super().__init__(key_expr)
        self._session, self._key = session, key_expr

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        self._session.out.append((self._key, payload, attachment))


class _Liveliness:
    def declare_token(self, key_expr: str) -> _Entity:
        return _Entity(key_expr)

    def declare_subscriber(self, key_expr: str, callback: Any, history: bool = False) -> _Entity:
        return _Entity(key_expr)


class FakeSession:
    """The part of ``zenoh.Session`` a :class:`Bus` uses, in process: puts are kept, callbacks are called."""

    def __init__(self) -> None:
        self.out: list[tuple[str, bytes, bytes | None]] = []
        self.callbacks: dict[str, Any] = {}

    def declare_publisher(self, key_expr: str, **options: Any) -> _Publisher:
        return _Publisher(self, key_expr)

    def declare_subscriber(self, key_expr: str, callback: Any) -> _Entity:
        self.callbacks[str(key_expr)] = callback
        return _Entity(str(key_expr))

    def liveliness(self) -> _Liveliness:
        return _Liveliness()

    def is_closed(self) -> bool:
        return False


class FakeSample:
    """What the bus reads of a ``zenoh.Sample``."""

    def __init__(self, key_expr: str, payload: bytes, attachment: bytes | None) -> None:
        self.key_expr = zenoh.KeyExpr(key_expr)
        self.payload = zenoh.ZBytes(payload)
        self.attachment = zenoh.ZBytes(attachment) if attachment is not None else None


def _tag(key_expr: str) -> int:
    return zlib.crc32(key_expr.encode())


def replay_inputs(n_ticks: int = N_TICKS, seed: int = SEED) -> list[tuple[str, bytes, bytes | None]]:
    """(key, payload, origin attachment) in arrival order: wheel states at 100 Hz, each frame tick followed
    by its command (20 Hz), and now and then samples the bus must drop. Plain JSON, so the inputs do not
    depend on the encoder under test."""
    rng = random.Random(seed)
    ws_key, cmd_key = key("r1", Topic.WHEEL_STATE), key("r1", Topic.COMMAND)
    ws_tag, cmd_tag = _tag(ws_key), _tag(cmd_key)
    ws_id, cmd_id = 0x1111222233334444, 0x5555666677778888
    out: list[tuple[str, bytes, bytes | None]] = []
    ws_seq = cmd_seq = 0
    v = w = 0.0
    speeds = [0.0] * 4
    epoch = 17

    def state_sample(state: dict[str, Any]) -> tuple[str, bytes, bytes]:
        nonlocal ws_seq
        ws_seq += 1
        return ws_key, json.dumps(state).encode(), ORIGIN.pack(1, ws_tag, ws_id, ws_seq - 1)

    def command_sample(cmd: dict[str, Any]) -> tuple[str, bytes, bytes]:
        nonlocal cmd_seq
        cmd_seq += 1
        return cmd_key, json.dumps(cmd).encode(), ORIGIN.pack(1, cmd_tag, cmd_id, cmd_seq - 1)

    for k in range(n_ticks):
        t = round(k * 0.01, 6)
        half = 0.9 * w  # half the nominal 1.8 m track times omega
        target = [v - half, v + half, v - half, v + half]
        speeds = [s + 0.08 * (g - s) + rng.gauss(0.0, 0.003) for s, g in zip(speeds, target, strict=True)]
        if k == 900:
            epoch += 1  # a robot restart
        state = {
            "stamp_s": t,
            "seq": k,
            "wheel_speed_mps": speeds,
            "drive_pressure_pa": [1.0e5 + 1.0e4 * rng.random() for _ in range(4)],
            "watchdog_tripped": 700 <= k < 704,
            "lockstep": False,
            "epoch": epoch,
        }
        out.append(state_sample(state))
        if k % 5 != 0 or 300 <= k < 360:  # no commands for 0.6 s: stale, the actuator's own brake
            continue
        phase = k // 5
        v = round(min(0.8, 0.02 * (phase % 50)), 2)
        w = round(0.05 * math.sin(phase / 7.0), 2)  # the planner's references move on a lattice
        mode = "BRAKE" if 500 <= k < 560 else ("WARNING" if phase % 37 == 0 else "RUN")
        cmd: dict[str, Any] = {
            "stamp_s": t,
            "v_mps": v,
            "omega_radps": w,
            "E_m": 0.5 + 3.0 * rng.random(),
            "O_m": 4.0 + (rng.random() if phase % 11 == 0 else 0.0),
            "mode": mode,
        }
        if phase % 31 == 5:
            cmd["E_m"], cmd["O_m"] = 4.2, 4.0  # E >= O: the barrier saturates
        out.append(command_sample(cmd))
        if phase % 23 == 7:
            # Every one of these must be dropped by the bus, none may reach the node.
            out.append(command_sample(dict(cmd, v_mps=float("nan"))))
            out.append(command_sample(dict(cmd, v_mps=25.0)))
            out.append(command_sample(dict(cmd, O_m=0.0)))
            out.append(command_sample(dict(cmd, extra=1)))
            out.append((cmd_key, json.dumps(cmd).encode(), ORIGIN.pack(1, cmd_tag, cmd_id, 0)))  # replayed
            out.append(state_sample(dict(state, wheel_speed_mps=speeds[:3])))
            out.append(state_sample(dict(state, wheel_speed_mps=[float("inf"), 0.0, 0.0, 0.0])))
            out.append(state_sample(dict(state, stamp_s=-1.0)))
            out.append(state_sample(dict(state, watchdog_tripped="maybe")))
            out.append((ws_key, json.dumps(state).encode(), None))  # no origin
            other = "goalreach/r2/wheel_state"
            out.append((other, json.dumps(state).encode(), ORIGIN.pack(1, _tag(other), ws_id, ws_seq)))
            out.append((ws_key, json.dumps(state).encode(), ORIGIN.pack(1, cmd_tag, ws_id, ws_seq)))
            out.append((ws_key, b"x" * 9000, ORIGIN.pack(1, ws_tag, ws_id, ws_seq)))  # over the cap
            out.append(state_sample({"stamp_s": t}))
            out.append((ws_key, b"{not json", ORIGIN.pack(1, ws_tag, ws_id, ws_seq)))
            ws_seq += 1
    return out


def replay(inputs: list[tuple[str, bytes, bytes | None]], record_dir: Path) -> dict[str, Any]:
    """Run ``inputs`` through a fresh node (realtime settings, timing recorded as in the fleet runs) and
    summarize what it published and counted."""
    session = FakeSession()
    recorder = Recorder(record_dir, "actuator", frozenset({Topic.COMMAND}), timing=True)
    bus = Bus(session, "r1", "actuator", recorder)  # type: ignore[arg-type]
    settings = Settings()
    node = ActuatorNode(bus, settings, ActuatorCore(load_params(settings.profile), load_maps()))
    # Robot time is replayed far faster than the wall clock: the same stamp checks, no rate bound.
    node.clock = StampGuard(1.0e12, slack_s=1.0e12)
    by_topic = {
        Topic.WHEEL_STATE.value: session.callbacks[key("r1", Topic.WHEEL_STATE)],
        Topic.COMMAND.value: session.callbacks[key("r1", Topic.COMMAND)],
    }
    for key_expr, payload, attachment in inputs:
        by_topic[key_expr.rsplit("/", 1)[1]](FakeSample(key_expr, payload, attachment))
    bus.close()
    whole = hashlib.sha256()
    blocks: list[str] = []
    block = hashlib.sha256()
    samples: list[dict[str, Any]] = []
    n_cmd = 0
    for key_expr, payload, attachment in session.out:
        assert attachment is not None and len(attachment) == ORIGIN.size, f"{key_expr}: no origin attached"
        canonical = key_expr.encode() + b" " + json.dumps(json.loads(payload), sort_keys=True).encode()
        whole.update(canonical + b"\n")
        block.update(canonical + b"\n")
        if key_expr.endswith("/wheel_cmd"):
            if n_cmd % 50 == 0:
                samples.append(json.loads(payload))
            n_cmd += 1
            if n_cmd % BLOCK == 0:
                blocks.append(block.hexdigest())
                block = hashlib.sha256()
    blocks.append(block.hexdigest())
    stats = bus.stats.as_dict()
    return {
        "published": len(session.out),
        "wheel_cmds": n_cmd,
        "digest": whole.hexdigest(),
        "block_digests": blocks,
        "samples": samples,
        "bus": {name: stats[name] for name in ("received", "oversize", "wrong_key", "unsourced", "replay")}
        | {"malformed": stats["malformed"]},
        "node": dict(vars(node.stats)),
    }


def test_replayed_sequence_gives_the_recorded_wire_output(tmp_path: Path) -> None:
    logging.disable(logging.WARNING)  # the replay's drops and brakes log by design
    try:
        got = replay(replay_inputs(), tmp_path)
    finally:
        logging.disable(logging.NOTSET)
    want = json.loads(REFERENCE.read_text())
    assert got["bus"] == want["bus"], "the bus dropped other samples than when the reference was recorded"
    assert got["node"] == want["node"], "the node counted other events"
    assert got["wheel_cmds"] == want["wheel_cmds"] and got["published"] == want["published"]
    for i, (a, b) in enumerate(zip(got["samples"], want["samples"], strict=True)):
        assert a == b, f"wheel command {50 * i} differs from the reference"
    for i, (a, b) in enumerate(zip(got["block_digests"], want["block_digests"], strict=True)):
        assert a == b, f"the output differs from the reference from wheel command {BLOCK * i} on"
    assert got["digest"] == want["digest"]


if __name__ == "__main__":
    import tempfile

    logging.disable(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        REFERENCE.write_text(json.dumps(replay(replay_inputs(), Path(tmp)), indent=1) + "\n")
