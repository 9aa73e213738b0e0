"""The one place that turns settings into a Zenoh session, and typed pub/sub on top of it.

Every service opens its session with :func:`open_session` and talks through :class:`Bus`, which encodes
and decodes the message models of :mod:`shared.messages` on the keys of :mod:`shared.keys`. A payload
larger than its topic's cap (:data:`MAX_PAYLOAD_BYTES`) is dropped before it is parsed; one that fails
validation is dropped after; both are counted (:class:`BusStats`) and logged (rate-limited), and neither
reaches a service's core.

Every sample also says where it comes from (issue 14): each publisher attaches an :class:`Origin`, a
random 64-bit publisher id (new at every declaration, so a restarted process is a new publisher) and its
own sequence number, bound to the key it publishes on. Before a subscriber decodes a sample it checks, in
this order and at the cost of a few dictionary and struct operations: the size; the key (exactly the
subscribed robot's and topic's, so a put on another robot's key or on a wildcard never reaches a
robot-scoped handler); the origin (present, this version, published for this key); and the sequence (newer
than the last one heard from that publisher, else a replay: :class:`ReplayWindow`, a bounded LRU of
publishers per subscription). Each drop is counted per topic and reason in :class:`BusStats` (exported by
:mod:`shared.metrics`) and logged, rate-limited. The origin is a claim, not a signature: it stops re-puts
of captured samples, duplicates and messages sent to the wrong robot; forgeries are the router's access
control's to refuse (README "Security").

Zenoh runs subscriber callbacks on its own threads. The per-robot services handle their messages in those
callbacks under one lock per service (:class:`CallbackGate`), which also catches what a handler raises: the
service's fallback then publishes its safe output, so an exception never silently drops a command (README,
"Fail safe"). Consumers that want one thread of their own instead (tests, the wheel-loop bench of
:mod:`services.robot.bench`) let the callbacks push into a bounded :class:`Inbox` and drain it; the mission
service's bridge does the same with its own :class:`services.mission.inbox.BoundedInbox`.
"""

from __future__ import annotations

import json
import logging
import secrets
import struct
import threading
import time
import zlib
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Generic, Literal, TypeVar

import zenoh

from shared.keys import (
    PREFIX,
    Topic,
    alive_key,
    alive_pattern,
    check_id,
    heartbeat_key,
    heartbeat_pattern,
    key,
    parse_alive_key,
    parse_key,
)
from shared.lossy import AliveMerge, EventRefresher, Heartbeat, stop_thread
from shared.messages import TOPIC_MODELS, Message, MessageError, decode, encode
from shared.settings import BusSettings, RecordSettings

log = logging.getLogger(__name__)

# Low-rate topics where a lost message changes what the system does.
EVENT_TOPICS = frozenset(
    {
        Topic.MISSION_GOAL,
        Topic.MISSION_CONTROL,
        Topic.TRANSITION,
        Topic.GOAL_EVENT,
        Topic.FAULT,
        Topic.FAULT_EVENT,
        Topic.ACTIVE_GOAL,
    }
)

M = TypeVar("M", bound=Message)

# Largest payload accepted per topic, checked before parsing (issue 15: a flood of huge junk must cost a
# length check, not a parse). The biggest real messages are a 1000-goal mission (about 60 kB) and a wheel
# command with its telemetry (about 0.7 kB); everything else is a few hundred bytes.
DEFAULT_MAX_PAYLOAD_BYTES = 8 * 1024
MAX_PAYLOAD_BYTES: dict[Topic, int] = {Topic.MISSION_GOAL: 128 * 1024}
# diag/ping echoes: a round-trip probe needs a few bytes, never megabytes.
MAX_PING_BYTES = 1024


def max_payload_bytes(topic: Topic) -> int:
    return MAX_PAYLOAD_BYTES.get(topic, DEFAULT_MAX_PAYLOAD_BYTES)


# Why a received sample is dropped before its service sees it, in the order the checks run.
DROP_REASONS = ("oversize", "wrong_key", "unsourced", "replay", "malformed")


class BusStats:
    """Per-topic counters of what a bus received and dropped (thread-safe enough: one ``+=`` per event).

    Drops before the handler (:data:`DROP_REASONS`): ``oversize`` (over the topic's cap), ``wrong_key``
    (not the subscribed robot's key, or an origin published for another key), ``unsourced`` (no or an
    unreadable origin attachment), ``replay`` (a publisher's sequence number that is not newer than the
    last one heard from it), ``malformed`` (failed validation). ``rejected`` counts what a service's own
    checks refused after decoding (a stamp against the robot clock, a wheel command answering no recent
    state), by reason and topic (:meth:`Bus.reject`).
    """

    def __init__(self) -> None:
        self.received: dict[str, int] = {}
        self.oversize: dict[str, int] = {}
        self.wrong_key: dict[str, int] = {}
        self.unsourced: dict[str, int] = {}
        self.replay: dict[str, int] = {}
        self.malformed: dict[str, int] = {}
        self.rejected: dict[str, dict[str, int]] = {}  # reason -> topic -> count
        # Wall seconds spent in the service's handler per topic (Zenoh's callback thread, lock wait included):
        # a slow handler delays every later message of that subscription (shared/metrics.py exports them).
        self.callback_s: dict[str, float] = {}
        self.callback_max_s: dict[str, float] = {}
        # Stream subscriptions declared again after a silence (:class:`Resubscriber`), per topic.
        self.redeclared: dict[str, int] = {}
        self._windows: list[tuple[str, ReplayWindow]] = []
        self._windows_lock = threading.Lock()

    @staticmethod
    def _bump(table: dict[str, int], topic: str) -> None:
        table[topic] = table.get(topic, 0) + 1

    def add_callback_time(self, topic: str, seconds: float) -> None:
        self.callback_s[topic] = self.callback_s.get(topic, 0.0) + seconds
        if seconds > self.callback_max_s.get(topic, 0.0):
            self.callback_max_s[topic] = seconds

    def reject(self, topic: str, reason: str) -> None:
        """Count one message a service refused after decoding (``reason``: a short code)."""
        table = self.rejected.get(reason)
        if table is None:
            table = self.rejected.setdefault(reason, {})
        self._bump(table, topic)

    def drops(self) -> dict[str, dict[str, int]]:
        """Copies of the drop tables, ``reason -> topic -> count``, in :data:`DROP_REASONS` order."""
        return {reason: dict(getattr(self, reason)) for reason in DROP_REASONS}

    def watch(self, topic: str, window: ReplayWindow) -> None:
        """Follow a subscription's replay window, so that :meth:`forgotten` can report its evictions."""
        with self._windows_lock:
            self._windows.append((topic, window))

    def forgotten(self) -> dict[str, int]:
        """Publishers each topic's replay windows have evicted (least recently heard, over capacity)."""
        out: dict[str, int] = {}
        with self._windows_lock:
            for topic, window in self._windows:
                if window.evicted:
                    out[topic] = out.get(topic, 0) + window.evicted
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": dict(self.received),
            **self.drops(),
            "rejected": {reason: dict(table) for reason, table in self.rejected.items()},
            "publishers_forgotten": self.forgotten(),
            "redeclared": dict(self.redeclared),
        }


# -- where a sample comes from (issue 14) ----------------------------------------------------------

# The origin attachment of every sample (little-endian, 21 bytes): version, CRC-32 of the key the publisher
# declared, the publisher's random 64-bit id, its sequence number (0, 1, 2, ... per publisher).
ORIGIN = struct.Struct("<BIQQ")
ORIGIN_VERSION = 1
# Publishers one subscription remembers; a fleet-wide subscription hears one per robot and producer, a
# robot's own a handful (plus one per restart). 1024 entries take about 150 KiB (tracemalloc).
REPLAY_PUBLISHERS = 1024


def key_tag(key_expr: str) -> int:
    """The 32-bit tag of a key in an origin (CRC-32 of its UTF-8): which key a publisher declared."""
    return zlib.crc32(key_expr.encode())


class Origin:
    """One publisher's origin attachments: its random id, the tag of its key, and a sequence number.

    The id is drawn from the OS's randomness at every declaration, never derived from the session, the
    service or a seed: a restarted publisher (or a second one on the same key) is a new publisher whose
    sequence starts at 0, not a replay of the old one. Not thread-safe: its publisher serializes puts.
    """

    def __init__(self, key_expr: str, publisher_id: int | None = None) -> None:
        self.key_expr = key_expr
        self.publisher_id = secrets.randbits(64) if publisher_id is None else publisher_id
        self.seq = 0
        self._tag = key_tag(key_expr)

    def next(self) -> bytes:
        """The attachment of the next sample; the sequence number advances."""
        out = ORIGIN.pack(ORIGIN_VERSION, self._tag, self.publisher_id, self.seq)
        self.seq += 1
        return out


class ReplayWindow:
    """The newest sequence number heard from each publisher of one subscription, as a bounded LRU.

    Zenoh keeps one publisher's samples in order on the way to a subscriber, so a sequence number that is
    not newer than the last one heard from its publisher is a replay (or a duplicate): refused. Gaps are
    fine (streams drop under congestion). A publisher not heard from for longer than the ``capacity`` most
    recent others is forgotten (``evicted``); its next sample is then taken as a new publisher's.
    """

    def __init__(self, capacity: int = REPLAY_PUBLISHERS) -> None:
        if capacity < 1:
            raise ValueError(f"a replay window holds at least one publisher, not {capacity}")
        self.capacity = capacity
        self.evicted = 0
        self._last: OrderedDict[int, int] = OrderedDict()
        self._lock = threading.Lock()  # Zenoh may call one subscriber from several threads

    def check(self, publisher_id: int, seq: int) -> bool:
        """True (and remembered) when ``seq`` is newer than anything heard from ``publisher_id``."""
        with self._lock:
            last = self._last.get(publisher_id)
            if last is not None:
                if seq <= last:
                    return False
                self._last.move_to_end(publisher_id)
            elif len(self._last) >= self.capacity:
                self._last.popitem(last=False)
                self.evicted += 1
            self._last[publisher_id] = seq
            return True

    def __len__(self) -> int:
        return len(self._last)


# The priority every publisher uses (Zenoh's default, "data") and its transmit queue, in batches.
TX_PRIORITY = "data"
ZENOH_DEFAULT_TX_QUEUE = 2
TX_QUEUE_BATCHES = 16  # Zenoh allows at most 16 (its ring buffer, RBLEN)
# How a client redials its router after losing it (zenoh_config).
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}
# How long one attempt waits for the other side's handshake, and what a lossy (UDP) session waits instead.
OPEN_TIMEOUT_KEY = "transport/unicast/open_timeout"
ACCEPT_TIMEOUT_KEY = "transport/unicast/accept_timeout"  # the same for the listening side (Zenoh: 10 s too)
LEASE_KEY = "transport/link/tx/lease"
LOSSY_LEASE_MS = 3_000
ZENOH_DEFAULTS_MS = {OPEN_TIMEOUT_KEY: 10_000, ACCEPT_TIMEOUT_KEY: 10_000, LEASE_KEY: 10_000}
LOSSY_OPEN_TIMEOUT_MS = 1_000


def zenoh_config(bus: BusSettings) -> zenoh.Config:
    """Build a ``zenoh.Config`` from bus settings: optional file first, then mode, endpoints, scouting."""
    conf = zenoh.Config.from_file(str(bus.config_file)) if bus.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(bus.mode))
    if bus.connect:
        conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
        conf.insert_json5("connect/timeout_ms", json.dumps(round(bus.connect_timeout_s * 1000)))
        conf.insert_json5("connect/exit_on_failure", "true")
    listen = bus.listen
    if not listen and bus.mode == "peer":
        # Peers gossip their listening locators so others can connect directly. Zenoh's default,
        # tcp/[::]:0, fails on IPv4-only hosts; stay on loopback when the whole network is loopback.
        loopback = all("127.0.0.1" in ep or "localhost" in ep for ep in bus.connect)
        listen = ["tcp/127.0.0.1:0"] if loopback else ["tcp/0.0.0.0:0"]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    # Zenoh's default transmit queue holds 2 batches per priority and drops a sample that waits 1 ms for
    # room. Every put here is express (its own batch), so a process that was not scheduled for a moment
    # and then sends its frames at once (the robot catching up on robot time, the localization answering
    # them) lost all but two of them on the way: measured at speed 4 with a CPU hog per core, 7 poses in a
    # row, and the supervisor braked with reference_stale. Our priority's queue now holds 16 batches (the
    # most Zenoh allows); a sustained flood still drops, after the same 1 ms. Memory is allocated lazily,
    # at most 16 x 64 KiB per link. A config file that sets its own size keeps it.
    key_size = f"transport/link/tx/queue/size/{TX_PRIORITY}"
    if json.loads(conf.get_json(key_size)) == ZENOH_DEFAULT_TX_QUEUE:
        conf.insert_json5(key_size, json.dumps(TX_QUEUE_BATCHES))
    # A client whose router went away redials for ever (``exit_on_failure`` governs only the first
    # connection), backing off 1, 2, 4, 4 s by default: measured across four hosts, every session came back
    # 3.75 s after the restarted router listened. 250 ms doubling to 1 s brought them back in 0.51 s, for
    # one attempt per second while it is away (README "Across hosts, measured"). The secure configs of
    # ``goalreach deploy init`` write the same; a config file that sets its own retry keeps it.
    if bus.connect and json.loads(conf.get_json("connect/retry")) is None:
        conf.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
    # Over UDP a handshake datagram can be lost, and Zenoh then waits its whole open timeout (10 s) before
    # the next attempt: measured, a supervisor behind the 5 % relay gave up joining after two such waits and
    # the row never started. A second here lets the retry above try again about ten times as often.
    # The listening side likewise (its accept timeout), and the lease: when only the last handshake datagram
    # (the router's OpenAck) is lost, the router holds an open transport for this session and refuses its
    # next attempts until that transport's lease runs out (10 s by default; seen in Zenoh's debug log with
    # /tmp-only probes at 20 % loss: 1 of 10 opens failed after 20 s). A 3 s lease, still 4 keep-alives per
    # lease, frees it sooner; at 5 % loss 4 keep-alives in a row are lost once in a day of an idle session.
    if _lossy(conf):
        for key_path, lossy_ms in (
            (OPEN_TIMEOUT_KEY, LOSSY_OPEN_TIMEOUT_MS),
            (ACCEPT_TIMEOUT_KEY, LOSSY_OPEN_TIMEOUT_MS),
            (LEASE_KEY, LOSSY_LEASE_MS),
        ):
            if json.loads(conf.get_json(key_path)) == ZENOH_DEFAULTS_MS[key_path]:
                conf.insert_json5(key_path, json.dumps(lossy_ms))
    return conf


@contextmanager
def open_session(bus: BusSettings) -> Iterator[zenoh.Session]:
    """Open a Zenoh session for the settings and close it on exit (an unclosed session can hang exit)."""
    conf = zenoh_config(bus)
    lossy = _lossy(conf)
    session = _open_lossy(bus) if lossy and bus.connect else zenoh.open(conf)
    if lossy:
        _LOSSY_SESSIONS.add(id(session))
    try:
        yield session
    finally:
        _LOSSY_SESSIONS.discard(id(session))
        session.close()


# One try of a lossy session at joining before a fresh session tries (open_session, _open_lossy).
LOSSY_JOIN_TRY_S = 5.0


def _open_lossy(bus: BusSettings) -> zenoh.Session:
    """Join over a lossy link: fresh sessions, each allowed ``LOSSY_JOIN_TRY_S``, until the connect timeout.

    One session's own retries were not enough: in /tmp-only probes through the relay at 20 % loss, 1 of 10
    sessions made ten attempts in 20 s and had no answer to any (the router's debug log: each accept
    waited for a handshake datagram that never came), while every fresh session after it joined within 3 s.
    A fresh session is a new Zenoh id and new sockets, so whatever the router still holds of the old one
    cannot swallow its handshake.
    """
    deadline = time.monotonic() + bus.connect_timeout_s
    while True:
        left = deadline - time.monotonic()
        try_s = min(LOSSY_JOIN_TRY_S, max(left, 0.1))
        conf = zenoh_config(bus.model_copy(update={"connect_timeout_s": try_s}))
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() + 0.1 >= deadline:
                raise
            log.warning("no answer over the lossy link in %.1f s; joining again with a fresh session", try_s)


# Sessions (by id, while open) with a link that can lose a declaration: Zenoh over UDP.
_LOSSY_SESSIONS: set[int] = set()


def _lossy(conf: zenoh.Config) -> bool:
    endpoints: list[Any] = []
    for path in ("connect/endpoints", "listen/endpoints"):
        value = json.loads(conf.get_json(path))
        if isinstance(value, list):
            endpoints += value
        elif isinstance(value, dict):  # per-mode endpoints: {"router": [...], "peer": [...], ...}
            endpoints += [ep for eps in value.values() for ep in eps]
    return any(str(ep).startswith("udp/") for ep in endpoints)


class _RateLimitedLog:
    """Log the first drop of each kind, then at most one summary line every ``period_s``."""

    def __init__(self, period_s: float = 5.0) -> None:
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._count: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, text: str, what: str = "dropped message") -> None:
        now = time.monotonic()
        with self._lock:
            self._count[kind] = self._count.get(kind, 0) + 1
            last = self._last.get(kind)
            if last is not None and now - last < self._period_s:
                return
            self._last[kind] = now
            count = self._count[kind]
        log.warning("%s (%d so far): %s", what, count, text)

    def event(self, kind: str, text: str, exc: BaseException | None = None) -> None:
        """Like :meth:`warn` for errors: the first of each kind with its traceback, then summaries."""
        now = time.monotonic()
        with self._lock:
            self._count[kind] = self._count.get(kind, 0) + 1
            last = self._last.get(kind)
            if last is not None and now - last < self._period_s:
                return
            first = last is None
            self._last[kind] = now
            count = self._count[kind]
        log.error("%s (%d so far)", text, count, exc_info=exc if first else None)


RecordFormat = Literal["jsonl", "mcap"]
RECORD_FORMATS: tuple[RecordFormat, ...] = ("jsonl", "mcap")


class _McapSink:
    """A flight record as an MCAP file (https://mcap.dev): one channel per topic, the payload as sent.

    Message encoding ``json``; each topic's schema (``jsonschema``) is generated from its model in
    :data:`shared.messages.TOPIC_MODELS` when the topic is first written; ``log_time`` and ``publish_time``
    are the message's robot time (``stamp_s``) in nanoseconds, ``sequence`` its ``seq``. An MCAP file is
    complete only once :meth:`close` has written its summary: a process that was killed leaves the chunks
    written so far (readable with ``mcap.stream_reader``, or ``mcap recover``) and loses the chunk in
    progress. A second process of the same service writes ``<service>.1.mcap``, and so on: MCAP files
    cannot be appended to.
    """

    CHUNK_BYTES = 256 * 1024  # what a killed process loses at most (uncompressed)

    def __init__(self, directory: Path, service: str) -> None:
        # Imported here: only a process that records MCAP needs the package.
        from mcap.writer import CompressionType, Writer

        path = directory / f"{service}.mcap"
        n = 0
        while path.exists():
            n += 1
            path = directory / f"{service}.{n}.mcap"
        self.path = path
        self._file = path.open("wb")
        self._writer = Writer(self._file, chunk_size=self.CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="goalreach")
        self._channels: dict[Topic, int] = {}

    def write(self, topic: Topic, payload: bytes, stamp_s: float, seq: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            model = TOPIC_MODELS[topic]
            schema = self._writer.register_schema(
                name=f"goalreach.{model.__name__}",
                encoding="jsonschema",
                data=json.dumps(model.model_json_schema()).encode(),
            )
            channel = self._channels[topic] = self._writer.register_channel(topic.value, "json", schema)
        ns = max(0, round(stamp_s * 1e9))
        self._writer.add_message(channel, log_time=ns, publish_time=ns, data=payload, sequence=seq)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


class Recorder:
    """A flight recorder at the source: appends what one process publishes to ``<dir>/<service>.jsonl``.

    One line per message, ``{"topic": <name>, "msg": <the payload as sent>}``. With ``fmt="mcap"``
    (``GOALREACH_RECORD_FORMAT=mcap``, read by :func:`shared.runtime.serve`) the same messages go to an MCAP
    file instead, ``<dir>/<service>.mcap`` (:class:`_McapSink`), for Foxglove and the MCAP tools; the
    experiments read the JSONL records. Reading a stream back from
    its publisher's record costs the stream nothing, where one more live subscriber costs every publish a
    write to one more link; on the lockstep critical path that was measured at several percent of the
    experiments' wall time (services/experiments/runner.py records poses, references and commands this
    way). Buffered; :meth:`close` (called by :meth:`Bus.close`) flushes it.

    With ``timing``, it also notes the ``time.perf_counter()`` (CLOCK_MONOTONIC: one clock for every
    process of a host) at which each message of any topic is put and at which each received one enters its
    callback, and writes them to ``<service>.timing.tsv`` on close: ``t_s kind topic stamp_s`` per line.
    :mod:`services.experiments.timing` turns the files of a run into per-hop latencies.
    """

    def __init__(
        self,
        directory: Path,
        service: str,
        topics: frozenset[Topic] | None = None,
        timing: bool = False,
        fmt: RecordFormat = "jsonl",
    ) -> None:
        if fmt not in RECORD_FORMATS:
            raise ValueError(f"record format must be one of {', '.join(RECORD_FORMATS)}, not {fmt!r}")
        directory.mkdir(parents=True, exist_ok=True)
        self.directory = directory
        self.service = service
        self.fmt = fmt
        self.path = directory / f"{service}.{fmt}"
        self.timing_path = directory / f"{service}.timing.tsv"
        self.timing = timing
        self._marks: list[tuple[float, str, str, float]] = []
        self.topics = topics  # None: every topic
        self._file: BinaryIO | None = None  # opened by the first write: no empty files
        self._mcap: _McapSink | None = None  # likewise
        self._closed = False
        self._lock = threading.Lock()

    @classmethod
    def from_settings(
        cls, settings: RecordSettings, service: str, fmt: RecordFormat = "jsonl"
    ) -> Recorder | None:
        if settings.directory is None:
            return None
        topics = frozenset(Topic(t) for t in settings.topics) or None
        return cls(settings.directory, service, topics, settings.timing, fmt)

    def wants(self, topic: Topic) -> bool:
        return self.topics is None or topic in self.topics

    def write(self, topic: Topic, payload: bytes, stamp_s: float | None = None, seq: int = 0) -> None:
        """Record one payload as sent; ``stamp_s`` (robot time) and ``seq`` label it in an MCAP record
        (without ``stamp_s``, the payload's own ``stamp_s`` is read)."""
        with self._lock:
            if self._closed:
                return
            if self.fmt == "mcap":
                if self._mcap is None:
                    self._mcap = _McapSink(self.directory, self.service)
                    self.path = self._mcap.path
                if stamp_s is None:
                    stamp_s = float(json.loads(payload).get("stamp_s", 0.0))
                self._mcap.write(topic, payload, stamp_s, seq)
                return
            if self._file is None:
                self._file = self.path.open("ab")
            self._file.write(b'{"topic":"' + topic.value.encode() + b'","msg":' + payload + b"}\n")

    def mark(self, kind: str, topic: Topic, stamp_s: float, t_s: float) -> None:
        """Note that a message of ``topic`` stamped ``stamp_s`` was put or received (``kind``) at ``t_s``."""
        # One append: atomic, no lock on the hot path. The topic itself: a StrEnum formats as its value in
        # close(), and its .value is an enum property lookup on every mark.
        self._marks.append((t_s, kind, topic, stamp_s))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._file is not None:
                self._file.close()
                self._file = None
            if self._mcap is not None:
                self._mcap.close()
                self._mcap = None
            if self._marks:
                with self.timing_path.open("a") as f:
                    f.writelines(
                        f"{t:.7f}\t{kind}\t{topic}\t{stamp!r}\n" for t, kind, topic, stamp in self._marks
                    )
                self._marks = []


def read_record(path: Path) -> Iterator[tuple[Topic, Message]]:
    """The messages of a :class:`Recorder` file (JSONL or, by its suffix, MCAP) in the order they were
    published.

    A line that does not parse (the last one of a process that was killed mid-write) is skipped; an MCAP
    file without its summary (a killed process) is read up to where it ends.
    """
    if path.suffix == ".mcap":
        yield from _read_mcap(path)
        return
    with path.open("rb") as f:
        for line in f:
            try:
                entry = json.loads(line)
                topic = Topic(entry["topic"])
                msg = TOPIC_MODELS[topic].model_validate(entry["msg"])
            except (ValueError, KeyError, TypeError):
                log.warning("%s: skipped a line that does not parse", path)
                continue
            yield topic, msg


def _read_mcap(path: Path) -> Iterator[tuple[Topic, Message]]:
    from mcap.exceptions import McapError
    from mcap.records import Channel
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    channels: dict[int, Topic] = {}
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = Topic(record.topic)
                elif isinstance(record, McapMessage) and record.channel_id in channels:
                    topic = channels[record.channel_id]
                    yield topic, TOPIC_MODELS[topic].model_validate_json(record.data)
        except (McapError, EOFError, ValueError, struct.error) as exc:
            log.warning("%s ends early (%s): read up to there", path, exc)


class SessionPut:
    """A publisher that declares nothing: every put names its key in full (``Session.put``).

    For a lossy session (a UDP link) only. A declared publisher maps its key to a small number once, and if
    that ``DeclareKeyExpr`` is lost the router discards every later sample as "Route data with unknown
    scope" for the rest of the session (measured: the 5 % UDP row of ``goalreach experiment impair`` lost
    every supervisor state; reproduced in ``tests/shared/test_resubscribe.py``). A put by full key needs no
    earlier message to have arrived, for a few more bytes per sample.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, **options: Any) -> None:
        self._session = session
        self.key_expr = zenoh.KeyExpr(key_expr)
        self._options = options

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        self._session.put(self.key_expr, payload, attachment=attachment, **self._options)

    def undeclare(self) -> None:
        """Nothing was declared."""


class TypedPublisher(Generic[M]):
    """Publishes one topic's messages with their :class:`Origin`; stamps ``seq`` with the origin's sequence
    number when the caller leaves it 0 (some topics carry their own: a wheel state its tick, a pose its
    frame's)."""

    def __init__(
        self,
        publisher: zenoh.Publisher | SessionPut,
        topic: Topic,
        recorder: Recorder | None = None,
        origin: Origin | None = None,
    ) -> None:
        self._publisher = publisher
        self.topic = topic
        self.origin = origin if origin is not None else Origin(str(publisher.key_expr))
        self._lock = threading.Lock()
        self._recorder = recorder if recorder is not None and recorder.wants(topic) else None
        self._timing = recorder if recorder is not None and recorder.timing else None

    @property
    def next_seq(self) -> int:
        """The sequence number of the next put: a caller that serializes its own puts builds its message with
        it, and :meth:`put` need not copy the (frozen) message to number it."""
        return self.origin.seq

    def put(self, msg: M) -> None:
        with self._lock:
            if msg.seq == 0 and self.origin.seq != 0:  # numbering the first put 0 changes nothing
                msg = msg.model_copy(update={"seq": self.origin.seq})
            payload = encode(msg)
            if self._timing is not None:
                self._timing.mark("put", self.topic, msg.stamp_s, time.perf_counter())
            self._publisher.put(payload, attachment=self.origin.next())
            if self._recorder is not None:
                self._recorder.write(self.topic, payload, msg.stamp_s, msg.seq)

    def close(self) -> None:
        self._publisher.undeclare()


@dataclass(frozen=True)
class Received:
    """A decoded message with where it came from."""

    topic: Topic
    robot_id: str
    msg: Message


class Inbox:
    """A bounded FIFO that several subscriptions feed (:meth:`Bus.subscribe_into`) and one thread drains: a
    test's or a bench's own loop (the services handle messages in their callbacks, :class:`CallbackGate`).

    Built on a deque and a condition rather than ``queue.SimpleQueue``: CPython 3.11's SimpleQueue can turn
    a nearly expired ``get(timeout)`` into an unbounded wait (a negative remaining timeout means "forever"),
    which froze a real-time robot loop once. ``Lock.acquire`` under ``Condition.wait`` clamps it correctly.
    """

    def __init__(self, maxlen: int = 100_000) -> None:
        # Bounded: a flood fills it to ``maxlen`` and then drops the oldest (counted in ``dropped``) instead
        # of growing without limit.
        self._items: deque[Any] = deque(maxlen=maxlen)
        self._ready = threading.Condition(threading.Lock())
        self.dropped = 0

    def push(self, item: Any) -> None:
        with self._ready:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self._ready.notify()

    def get(self, timeout_s: float | None) -> Any | None:
        """The oldest item, waiting up to ``timeout_s`` (None: forever); None when nothing came."""
        with self._ready:
            if not self._items:
                if timeout_s is None:
                    while not self._items:
                        self._ready.wait()
                else:
                    deadline = time.monotonic() + timeout_s
                    while not self._items:
                        left = deadline - time.monotonic()
                        if left <= 0.0:
                            return None
                        self._ready.wait(left)
            return self._items.popleft()

    def __len__(self) -> int:
        with self._ready:
            return len(self._items)


class CallbackGate:
    """A service's one lock, shared by its Zenoh callbacks and its own thread, and the switch that stops the
    callbacks once the service has stopped.

    Services handle messages in the callbacks themselves (README, "Bus contract"): :meth:`wrap` runs a handler
    under the lock while the gate is open, so Zenoh's threads never run two handlers of one service at once,
    and :meth:`call` answers a handler's exception with ``on_error`` (the service's safe output). ``lock`` is
    a condition, so the service's thread (its ``run``: timeouts, periodic output) can wait on it.
    """

    def __init__(self, on_error: Callable[[Received, Exception], None] | None = None) -> None:
        # The callbacks take the condition's mutex itself: the same lock, without the condition's Python-level
        # __enter__ and __exit__ on every message.
        self._mutex = threading.Lock()
        self.lock = threading.Condition(self._mutex)
        self.closed = False  # set under the lock
        self.on_error = on_error
        self.errors = 0  # handler exceptions caught
        self.fallback_errors = 0  # exceptions of the fallback itself
        self._log = _RateLimitedLog()

    def wrap(self, handle: Callable[[Received], None]) -> Callable[[Received], None]:
        def on_message(item: Received) -> None:
            with self._mutex:
                if not self.closed:
                    self.call(handle, item)

        return on_message

    def call(self, handle: Callable[[Received], None], item: Received) -> None:
        """Run ``handle(item)`` (the caller holds the lock); an exception is counted, logged and answered by
        the service's fallback (its safe output), never passed to Zenoh's thread where it would vanish."""
        try:
            handle(item)
        except Exception as exc:  # noqa: BLE001 - any failure of a core must end in the safe output
            self.errors += 1
            self._log.event(
                f"handler:{item.topic.value}",
                f"handler for {item.topic.value} raised {type(exc).__name__}: {exc}",
                exc,
            )
            if self.on_error is not None:
                try:
                    self.on_error(item, exc)
                except Exception as exc2:  # noqa: BLE001 - the last line of defence must not raise either
                    self.fallback_errors += 1
                    self._log.event("fallback", f"fallback raised {type(exc2).__name__}: {exc2}", exc2)

    def close(self) -> None:
        """Stop the callbacks (from a thread that does not hold the lock)."""
        with self.lock:
            self.closed = True


# A stream subscription that has heard nothing for this long is declared again (Resubscriber), then after
# twice as long, up to the cap; any sample resets it. Streams run at 20 or 100 Hz, so 2 s is 40 periods.
REDECLARE_AFTER_S = 2.0
REDECLARE_MAX_S = 30.0
REDECLARE_CHECK_S = 0.25


def redeclare_key(key_expr: str, attempt: int) -> str:
    """``key_expr`` spelled for a lossy session's ``attempt``-th declaration (1, 2, ...; 0: as it is): the
    same keys matched, no key-expression mapping declared, a different spelling each time.

    Zenoh maps key expressions to small numbers once per session and sends later messages by number: a
    declared key itself, and for a key with a wildcard the part before its first wildcard chunk (a
    *prefix*: ``goalreach/r1/`` for ``goalreach/r1/pose$*``), which every later key starting with it then
    reuses, puts included. Over UDP the one datagram that carried a mapping can be lost, and the router then
    refuses everything sent on it for the rest of the session ("Unknown wire expr", "Route data with unknown
    scope"). Measured in ``goalreach experiment impair`` (UDP 5 %, seed 1): a lost prefix mapping left the
    supervisor deaf to every respelled stream and its heartbeats unrouted for minutes. So a ``$*`` (any
    characters, none included) goes into the *first* chunk: nothing precedes the first wildcard chunk, Zenoh
    declares no mapping, and every declaration carries its whole key. It moves with the attempt
    (``$*goalreach/...``, ``g$*oalreach/...``, ...: the spellings cycle). What else the spelling matches
    (``xgoalreach/...``), the subscription's :class:`Intake` drops (its key check is exact).
    """
    head, sep, rest = key_expr.partition("/")
    if attempt <= 0 or head in ("*", "**") or "$*" in head:
        return key_expr
    at = (attempt - 1) % (len(head) + 1)
    return f"{head[:at]}$*{head[at:]}{sep}{rest}"


class Watched:
    """One stream subscription the :class:`Resubscriber` follows."""

    def __init__(self, topic: Topic | str, key_expr: str, callback: Callable[[zenoh.Sample], None]) -> None:
        self.topic = topic
        self.name = topic.value if isinstance(topic, Topic) else topic
        self.key_expr = key_expr
        self.callback = callback
        self.sub: Any = None
        self.heard = time.monotonic()
        self.after_s = REDECLARE_AFTER_S
        self.closed = False
        self.attempts = 0


class Resubscriber:
    """Declares a silent stream subscription again (issue 14: dead routes over lossy links).

    Zenoh 1.10 sends a declaration once and, over UDP, never again: a subscriber declared while its
    datagram was lost is unknown to the router for the rest of the session, and the stream stays silent
    (measured: ``goalreach experiment impair``, UDP 5 %; reproduced in ``tests/shared/test_resubscribe.py``,
    a subscriber declared during total loss heard nothing in 8 s). A stream subscription that has heard
    nothing for ``REDECLARE_AFTER_S`` is undeclared and declared anew (not doubled: a doubled one would
    deliver every sample twice; a silent stream loses nothing in the gap), then after twice as long, up to
    ``REDECLARE_MAX_S``; any sample resets the back-off. Over a lossy session (``respell``: a UDP link)
    every declaration spells the key differently (:func:`redeclare_key`), because a lost key mapping makes the
    router refuse every later declaration of the same spelling. Over TCP and TLS a declaration is never
    lost, so there this fires only where a stream stopped for its own reasons (a dead producer), costs one
    declaration per back-off step, and keeps the exact key, which is what the access control of ``goalreach
    deploy init`` allows. Event topics are silent by nature, so they are not followed: over a lossy link
    their declarations stay Zenoh's to deliver (README "Zenoh over UDP").
    """

    def __init__(
        self, session: zenoh.Session, stats: BusStats, drops: _RateLimitedLog, respell: bool = False
    ) -> None:
        self._session = session
        self._respell = respell
        self._stats = stats
        self._drops = drops
        self._lock = threading.Lock()
        self._watched: list[Watched] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def declare(self, topic: Topic | str, key_expr: str, callback: Callable[[zenoh.Sample], None]) -> Watched:
        """Declare ``callback`` on ``key_expr`` and follow it; the callback must call :meth:`heard`."""
        entry = Watched(topic, key_expr, callback)
        # A lossy session declares no mapping from the first declaration on (redeclare_key).
        first = redeclare_key(key_expr, 1) if self._respell else key_expr
        entry.sub = self._session.declare_subscriber(first, callback)
        with self._lock:
            self._watched.append(entry)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="resubscriber", daemon=True)
                self._thread.start()
        return entry

    @staticmethod
    def heard(entry: Watched) -> None:
        """A sample arrived on ``entry`` (one float store: called for every sample)."""
        entry.heard = time.monotonic()
        entry.after_s = REDECLARE_AFTER_S

    def _run(self) -> None:
        while not self._stop.wait(REDECLARE_CHECK_S):
            now = time.monotonic()
            with self._lock:
                due = [e for e in self._watched if not e.closed and now - e.heard >= e.after_s]
                for entry in due:
                    self._redeclare(entry, now)

    def _redeclare(self, entry: Watched, now: float) -> None:
        if self._session.is_closed():
            self._stop.set()  # the session closed under an open bus: nothing left to follow
            return
        silent_s = now - entry.heard
        try:
            entry.sub.undeclare()
        except zenoh.ZError:
            pass  # a closing session took it already
        try:
            entry.attempts += 1
            spelled = redeclare_key(entry.key_expr, entry.attempts + 1) if self._respell else entry.key_expr
            entry.sub = self._session.declare_subscriber(spelled, entry.callback)
        except zenoh.ZError as exc:
            self._drops.event("redeclare", f"{entry.key_expr}: could not declare again: {exc}", exc)
            entry.closed = True
            return
        entry.heard = now
        entry.after_s = min(2.0 * entry.after_s, REDECLARE_MAX_S)
        BusStats._bump(self._stats.redeclared, entry.name)
        self._drops.warn(
            f"{entry.name}:redeclare",
            f"{entry.key_expr}: nothing heard for {silent_s:.1f} s; subscription declared again",
            what="silent stream",
        )

    def followed(self) -> list[tuple[str, str, int]]:
        """``(topic, key expression declared now, times declared again)`` of every followed subscription."""
        with self._lock:
            return [(e.name, str(e.sub.key_expr), e.attempts) for e in self._watched if not e.closed]

    def close(self) -> None:
        """Stop following and undeclare every followed subscription."""
        stop_thread(self._stop, self._thread)
        with self._lock:
            for entry in self._watched:
                entry.closed = True
                try:
                    entry.sub.undeclare()
                except zenoh.ZError:
                    pass
            self._watched.clear()


class Intake:
    """The checks every received sample of one subscription passes before it is decoded, cheapest first:
    size, key, origin, replay (module docstring). Shared by :meth:`Bus.subscribe` and
    :func:`shared.rawbus.subscribe_raw`; each drop is counted per topic in :class:`BusStats` and logged,
    rate-limited.

    ``robot_id`` is the robot the subscription is for, or ``"*"`` for every robot: then the key must name
    one valid robot id (not a wildcard) and the sample is attributed to it.
    """

    def __init__(
        self,
        stats: BusStats,
        drops: _RateLimitedLog,
        topic: Topic,
        robot_id: str,
        max_bytes: int,
        capacity: int = REPLAY_PUBLISHERS,
    ) -> None:
        self.topic = topic
        self.name = topic.value
        self.robot_id = robot_id
        self.any_robot = robot_id == "*"
        self.key_expr = f"{PREFIX}/*/{topic.value}" if self.any_robot else key(robot_id, topic)
        self.max_bytes = max_bytes
        self.window = ReplayWindow(capacity)
        self._tag = key_tag(self.key_expr)  # of this robot's key; a fleet-wide one tags each sample's own
        self._stats = stats
        self._drops = drops
        stats.watch(self.name, self.window)

    def admit(self, sample: zenoh.Sample) -> str | None:
        """The robot id ``sample`` is for, or None when it is dropped (counted and logged)."""
        stats, name = self._stats, self.name
        size = len(sample.payload)
        if size > self.max_bytes:
            BusStats._bump(stats.oversize, name)
            self._drops.warn(f"{name}:size", f"{sample.key_expr}: {size} bytes > cap {self.max_bytes}")
            return None
        key_s = str(sample.key_expr)
        if self.any_robot:
            try:
                sender, rest = parse_key(key_s)
                check_id(sender, "robot id")
            except ValueError as exc:
                self._wrong_key(key_s, str(exc))
                return None
            if rest != name:
                self._wrong_key(key_s, f"not a {name} key")
                return None
            tag = key_tag(key_s)
        else:
            if key_s != self.key_expr:
                self._wrong_key(key_s, f"not {self.key_expr} (another robot's key or a wildcard)")
                return None
            sender = self.robot_id
            tag = self._tag
        attachment = sample.attachment
        if attachment is None or len(attachment) != ORIGIN.size:
            BusStats._bump(stats.unsourced, name)
            self._drops.warn(f"{name}:origin", f"{key_s}: no origin attachment")
            return None
        version, tag_in, publisher_id, seq = ORIGIN.unpack(attachment.to_bytes())
        if version != ORIGIN_VERSION:
            BusStats._bump(stats.unsourced, name)
            self._drops.warn(f"{name}:origin", f"{key_s}: origin version {version}, not {ORIGIN_VERSION}")
            return None
        if tag_in != tag:
            self._wrong_key(key_s, "its origin was published for another key")
            return None
        if not self.window.check(publisher_id, seq):
            BusStats._bump(stats.replay, name)
            self._drops.warn(f"{name}:replay", f"{key_s}: publisher {publisher_id:016x} repeated seq {seq}")
            return None
        return sender

    def _wrong_key(self, key_s: str, why: str) -> None:
        BusStats._bump(self._stats.wrong_key, self.name)
        self._drops.warn(f"{self.name}:key", f"{key_s}: {why}")


class Bus:
    """Typed publish/subscribe and liveliness for one robot over an open session."""

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        service: str,
        recorder: Recorder | None = None,
        *,
        express: bool = True,
    ) -> None:
        self.session = session
        self.robot_id = robot_id
        self.service = service
        self.recorder = recorder
        # Express puts leave at once, each its own batch. ``express=False`` lets puts that meet in the
        # queue share a batch (at most Zenoh's 1 ms batching limit later): for a session that sends bursts
        # larger than its queue's 16 batches, such as one simulator putting every robot's frame at once,
        # where express puts past the 16th waited 1 ms and were dropped (services/robot/fleet.py).
        self.express = express
        self._entities: list[Any] = []
        self._drops = _RateLimitedLog()
        self.stats = BusStats()
        # A session with a link that can lose a declaration (UDP): publishers declare nothing and silent
        # subscriptions are respelled (SessionPut, Resubscriber).
        self.lossy = id(session) in _LOSSY_SESSIONS
        self.resubscriber = Resubscriber(session, self.stats, self._drops, self.lossy)
        # Event subscriptions declared anew now and then over a lossy session (shared.lossy).
        self.events = EventRefresher(session, redeclare_key) if self.lossy else None

    # -- publishing --------------------------------------------------------------------------------

    def publisher(self, topic: Topic, *, robot_id: str | None = None) -> TypedPublisher[Any]:
        """Declare a publisher for ``topic``.

        Every topic shares one priority so that messages a session sends on different topics keep their
        order on the link (the planner's goal event must not overtake its reference). Streams drop under
        congestion rather than block the sender; rare events block so that none is lost. Express: no
        batching delay, the control loop is latency-bound.
        """
        congestion = zenoh.CongestionControl.BLOCK if topic in EVENT_TOPICS else zenoh.CongestionControl.DROP
        key_expr = key(robot_id or self.robot_id, topic)
        pub = self.declare_publisher(key_expr, congestion_control=congestion, express=self.express)
        typed: TypedPublisher[Any] = TypedPublisher(pub, topic, self.recorder, Origin(key_expr))
        self._entities.append(pub)
        return typed

    def declare_publisher(self, key_expr: str, **options: Any) -> zenoh.Publisher | SessionPut:
        """A Zenoh publisher on ``key_expr``, or over a lossy session one that declares nothing
        (:class:`SessionPut`)."""
        if self.lossy:
            return SessionPut(self.session, key_expr, **options)
        return self.session.declare_publisher(key_expr, **options)

    # -- subscribing -------------------------------------------------------------------------------

    def subscribe(
        self, topic: Topic, on_message: Callable[[Received], None], *, robot_id: str | None = None
    ) -> None:
        """Subscribe to ``topic`` of one robot (``robot_id="*"`` for every robot, each message attributed to
        the robot its key names); only samples that pass :class:`Intake` and decode reach ``on_message``.
        A stream topic's subscription is declared again when it falls silent (:class:`Resubscriber`)."""
        model = TOPIC_MODELS[topic]
        intake = Intake(self.stats, self._drops, topic, robot_id or self.robot_id, max_payload_bytes(topic))
        timing = self.recorder if self.recorder is not None and self.recorder.timing else None
        stats = self.stats
        name = topic.value

        watched: Watched | None = None

        def callback(sample: zenoh.Sample) -> None:
            entered = time.perf_counter() if timing is not None else 0.0
            if watched is not None:
                Resubscriber.heard(watched)
            sender = intake.admit(sample)
            if sender is None:
                return
            try:
                msg = decode(model, sample.payload.to_bytes())
            except (MessageError, ValueError) as exc:
                BusStats._bump(stats.malformed, name)
                self._drops.warn(name, f"{sample.key_expr}: {exc}")
                return
            BusStats._bump(stats.received, name)
            if timing is not None:
                timing.mark("rcv", topic, msg.stamp_s, entered)
            handed = time.perf_counter()
            on_message(Received(topic, sender, msg))
            stats.add_callback_time(name, time.perf_counter() - handed)

        if topic in EVENT_TOPICS and self.events is not None:
            self.events.declare(intake.key_expr, callback)
        elif topic in EVENT_TOPICS:
            self._entities.append(self.session.declare_subscriber(intake.key_expr, callback))
        else:
            watched = self.resubscriber.declare(topic, intake.key_expr, callback)

    def subscribe_into(self, inbox: Inbox, *topics: Topic, robot_id: str | None = None) -> None:
        """Feed every message of ``topics`` into ``inbox`` as :class:`Received` items."""
        for topic in topics:
            self.subscribe(topic, inbox.push, robot_id=robot_id)

    # -- liveliness --------------------------------------------------------------------------------

    def serve_ping(self) -> None:
        """Echo ``diag/ping/<service>`` on ``diag/pong/<service>``: raw round trips to this process."""
        base = f"goalreach/{self.robot_id}/diag"
        pong = self.session.declare_publisher(f"{base}/pong/{self.service}", express=True)

        # Echoing is a single non-blocking put, so it is done on Zenoh's thread to measure the bus alone.
        # Only small probes are echoed: an echo of anything is an amplifier for whoever floods it.
        def echo(sample: zenoh.Sample) -> None:
            if len(sample.payload) <= MAX_PING_BYTES:
                pong.put(sample.payload.to_bytes())

        sub = self.session.declare_subscriber(f"{base}/ping/{self.service}", echo)
        self._entities.extend([pong, sub])

    def declare_alive(self) -> zenoh.LivelinessToken:
        """Hold this service's liveliness token until the bus is closed; over a lossy session also beat on
        ``goalreach/<id>/heartbeat/<service>`` (:class:`shared.lossy.Heartbeat`), since the token's one
        declaration may be lost."""
        token = self.session.liveliness().declare_token(alive_key(self.robot_id, self.service))
        self._entities.append(token)
        if self.lossy:
            self._entities.append(Heartbeat(self.session, heartbeat_key(self.robot_id, self.service)))
        return token

    def watch_alive(
        self, on_change: Callable[[str, str, bool], None], *, robot_id: str | None = None
    ) -> zenoh.Subscriber[None]:
        """Call ``on_change(robot_id, service, alive)`` for tokens present now and every later change.

        A service counts alive while its token is present or its heartbeat (sent over lossy links) is
        fresh (:class:`shared.lossy.AliveMerge`); without heartbeats that is the tokens alone."""

        watched = robot_id or self.robot_id
        merge = AliveMerge(on_change)
        self._entities.append(merge)

        def parse(sample: zenoh.Sample, what: str) -> tuple[str, str] | None:
            # A token may be declared on a wildcard (goalreach/*/alive/supervisor): it names no robot and
            # no service, so it must not count as one.
            try:
                kind = "alive" if what == "liveliness token" else "heartbeat"
                rid, service = parse_alive_key(str(sample.key_expr), kind)
                check_id(rid, "robot id")
                check_id(service, "service name")
                if watched != "*" and rid != watched:
                    raise ValueError(f"not robot {watched}'s")
            except ValueError as exc:
                BusStats._bump(self.stats.wrong_key, "alive")
                self._drops.warn("alive:key", f"{what} {sample.key_expr}: {exc}")
                return None
            return rid, service

        def callback(sample: zenoh.Sample) -> None:
            pair = parse(sample, "liveliness token")
            if pair is not None:
                merge.token(pair[0], pair[1], sample.kind == zenoh.SampleKind.PUT)

        beats: Watched | None = None

        def on_beat(sample: zenoh.Sample) -> None:
            if beats is not None:
                Resubscriber.heard(beats)
            if sample.kind != zenoh.SampleKind.PUT or len(sample.payload) > MAX_PING_BYTES:
                return
            pair = parse(sample, "heartbeat")
            if pair is not None:
                merge.beat(*pair)

        # On a lossy session spelled so that no mapping is declared (redeclare_key): a lost prefix mapping
        # would refuse the tokens declared after it under the same prefix.
        pattern = redeclare_key(alive_pattern(watched), 1) if self.lossy else alive_pattern(watched)
        sub = self.session.liveliness().declare_subscriber(pattern, callback, history=True)
        self._entities.append(sub)
        if self.lossy:
            # The beats' own declaration may be lost too: follow it like a stream.
            beats = self.resubscriber.declare("heartbeat", heartbeat_pattern(watched), on_beat)
        else:
            self._entities.append(self.session.declare_subscriber(heartbeat_pattern(watched), on_beat))
        return sub

    def reject(self, topic: Topic, reason: str, text: str) -> None:
        """Count (``stats.rejected``) and log, rate-limited, a message the service refused after decoding:
        a stamp against the robot clock, a wheel command answering no recent state."""
        self.stats.reject(topic.value, reason)
        self._drops.warn(f"{topic.value}:{reason}", text)

    def close(self) -> None:
        """Undeclare everything this bus declared (the session stays open)."""
        self.resubscriber.close()
        if self.events is not None:
            self.events.undeclare()
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError:
                # Already gone with a closing session; nothing left to release.
                pass
        self._entities.clear()
        if self.recorder is not None:
            self.recorder.close()


class AliveSet:
    """Thread-safe set of (robot_id, service) pairs whose liveliness tokens are present."""

    def __init__(self) -> None:
        self._alive: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)

    def update(self, robot_id: str, service: str, alive: bool) -> None:
        with self._changed:
            if alive:
                self._alive.add((robot_id, service))
            else:
                self._alive.discard((robot_id, service))
            self._changed.notify_all()

    def is_alive(self, robot_id: str, service: str) -> bool:
        with self._lock:
            return (robot_id, service) in self._alive

    def services(self, robot_id: str) -> set[str]:
        with self._lock:
            return {s for r, s in self._alive if r == robot_id}

    def robots(self) -> set[str]:
        with self._lock:
            return {r for r, _ in self._alive}

    def wait_for(self, robot_id: str, services: set[str], timeout_s: float) -> bool:
        """Block until every service of ``services`` is alive for ``robot_id``; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not services <= {s for r, s in self._alive if r == robot_id}:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True
