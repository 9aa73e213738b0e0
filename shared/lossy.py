"""Liveliness and event subscriptions over a link that loses declarations (Zenoh over UDP; issue 14).

Zenoh 1.10 sends each declaration once. Over UDP a lost datagram loses it for the rest of the session: a
liveliness token the router never heard (measured: ``goalreach experiment impair``, UDP 5 %, seed 1: the
supervisor's token never reached the actuator and the mission never started, failed closed), or an event
subscription that never hears its events (a supervisor deaf to ``mission_goal``). Streams recover by
themselves (:class:`shared.bus.Resubscriber`); these two need help, and only on a *lossy session* (one with
a ``udp/`` endpoint). Over TCP and TLS nothing here runs.

- :class:`Heartbeat`: a service that holds a token also puts a small message on
  ``goalreach/<id>/heartbeat/<service>`` every ``HEARTBEAT_PERIOD_S``, with a put that declares nothing
  (not on the token's own key: the session maps a key it declared a token on to a number, and a put on
  it goes out on that map, lost with the token's declaration: measured, "Route data with unknown scope").
- :class:`AliveMerge`: a watcher counts a service alive while its token is present *or* a heartbeat came in
  the last ``HEARTBEAT_TIMEOUT_S``, and reports a change only when that merged answer changes. A lost token
  declaration is then covered by the beats; a service that dies stops both (its session's tokens go with
  it, and the beats stop), so the watcher still sees it leave, at most ``HEARTBEAT_TIMEOUT_S`` late. The
  beats' subscription is a stream for the silence watch, so it is declared again if its own declaration is
  lost.
- :class:`EventRefresher`: every ``EVENT_REFRESH_S`` an event subscription is declared anew, respelled,
  *before* the old one is undeclared, so no moment is without one; an event that arrives on both in the
  overlap is delivered twice to the intake, whose replay window drops the second (counted as ``replay``).

Fail safe: every consumer keeps its own staleness guards, so a service the merge still counts alive for up to
``HEARTBEAT_TIMEOUT_S`` after its death commands nothing: its streams have stopped.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 0.2
# Five beats: at 5 % loss, five in a row are lost about once in three million seconds per service.
HEARTBEAT_TIMEOUT_S = 1.0
HEARTBEAT_PAYLOAD = b"1"
EVENT_REFRESH_S = 10.0


def stop_thread(stop: threading.Event, thread: threading.Thread | None, timeout_s: float = 2.0) -> None:
    """Set ``stop`` and wait for ``thread`` (unless it is the caller, or was never started)."""
    stop.set()
    if thread is not None and thread is not threading.current_thread():
        thread.join(timeout=timeout_s)


@dataclass
class _EventSub:
    """One event subscription an :class:`EventRefresher` declares anew."""

    key_expr: str
    callback: Callable[[zenoh.Sample], None]
    sub: Any
    attempts: int = 0


class Heartbeat:
    """Puts ``HEARTBEAT_PAYLOAD`` on ``key_expr`` every ``period_s`` until closed (a thread)."""

    def __init__(self, session: zenoh.Session, key_expr: str, period_s: float = HEARTBEAT_PERIOD_S) -> None:
        self._session = session
        self._key = key_expr
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                # Declares nothing (a put on the session): a lost datagram costs one beat, not the key.
                self._session.put(self._key, HEARTBEAT_PAYLOAD, express=True)
            except zenoh.ZError:
                if self._session.is_closed():
                    return
            self._stop.wait(self._period_s)

    def undeclare(self) -> None:
        """Stop beating (named like a Zenoh entity's, so a bus releases it with the rest)."""
        stop_thread(self._stop, self._thread)


class AliveMerge:
    """Token presence and heartbeats merged per ``(robot_id, service)``; ``on_change`` on merged changes."""

    def __init__(
        self, on_change: Callable[[str, str, bool], None], timeout_s: float = HEARTBEAT_TIMEOUT_S
    ) -> None:
        self._on_change = on_change
        self._timeout_s = timeout_s
        self._lock = threading.Lock()
        self._token: set[tuple[str, str]] = set()
        self._beat: dict[tuple[str, str], float] = {}  # last heartbeat, monotonic s
        self._alive: set[tuple[str, str]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="alive-merge", daemon=True)
        self._thread.start()

    def _settle(self, pair: tuple[str, str], now: float) -> tuple[str, str, bool] | None:
        """The merged answer for ``pair`` (the caller holds the lock); the change to report, if any."""
        beat = self._beat.get(pair)
        alive = pair in self._token or (beat is not None and now - beat <= self._timeout_s)
        if alive == (pair in self._alive):
            return None
        if alive:
            self._alive.add(pair)
        else:
            self._alive.discard(pair)
        return pair[0], pair[1], alive

    def _report(self, changes: list[tuple[str, str, bool]]) -> None:
        for rid, service, alive in changes:
            self._on_change(rid, service, alive)

    def token(self, robot_id: str, service: str, present: bool) -> None:
        pair = (robot_id, service)
        with self._lock:
            if present:
                self._token.add(pair)
            else:
                self._token.discard(pair)
            change = self._settle(pair, time.monotonic())
        self._report([change] if change else [])

    def beat(self, robot_id: str, service: str) -> None:
        pair = (robot_id, service)
        now = time.monotonic()
        with self._lock:
            self._beat[pair] = now
            change = self._settle(pair, now)
        self._report([change] if change else [])

    def expire(self, now: float | None = None) -> None:
        """Report the services whose beats stopped (and whose token is gone); run by the thread."""
        now = time.monotonic() if now is None else now
        with self._lock:
            changes = [c for pair in list(self._beat) if (c := self._settle(pair, now)) is not None]
            for pair, at in list(self._beat.items()):
                if now - at > self._timeout_s:
                    del self._beat[pair]
        self._report(changes)

    def _run(self) -> None:
        while not self._stop.wait(self._timeout_s / 5.0):
            self.expire()

    def undeclare(self) -> None:
        stop_thread(self._stop, self._thread)


class EventRefresher:
    """Declares event subscriptions anew every ``period_s``, each time under a new spelling."""

    def __init__(
        self,
        session: zenoh.Session,
        respell: Callable[[str, int], str],
        period_s: float | None = None,
    ) -> None:
        self._session = session
        self._respell = respell
        self._period_s = EVENT_REFRESH_S if period_s is None else period_s
        self._lock = threading.Lock()
        self._subs: list[_EventSub] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def declare(self, key_expr: str, callback: Callable[[zenoh.Sample], None]) -> None:
        sub = self._session.declare_subscriber(self._respell(key_expr, 1), callback)
        with self._lock:
            self._subs.append(_EventSub(key_expr, callback, sub))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="event-refresh", daemon=True)
                self._thread.start()

    def refresh(self) -> None:
        """Declare every subscription again (new spelling first, then the old one undeclared)."""
        with self._lock:
            for entry in self._subs:
                if self._session.is_closed():
                    return
                entry.attempts += 1
                spelled = self._respell(entry.key_expr, entry.attempts + 1)
                try:
                    fresh = self._session.declare_subscriber(spelled, entry.callback)
                except zenoh.ZError as exc:
                    log.warning("%s: could not declare the event subscription again: %s", entry.key_expr, exc)
                    continue
                old, entry.sub = entry.sub, fresh
                try:
                    old.undeclare()
                except zenoh.ZError:
                    pass

    def declared(self) -> list[tuple[str, int]]:
        """``(key expression declared now, times declared again)`` of each subscription."""
        with self._lock:
            return [(str(e.sub.key_expr), e.attempts) for e in self._subs]

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            self.refresh()

    def undeclare(self) -> None:
        stop_thread(self._stop, self._thread)
        with self._lock:
            for entry in self._subs:
                try:
                    entry.sub.undeclare()
                except zenoh.ZError:
                    pass
            self._subs.clear()
