"""The bridge's bounded inbox: what the Zenoh callbacks hand to the one worker thread, with drop counters.

The worker writes events to SQLite (a durable commit each), so a flood on the bus (a rogue or broken
publisher) can outrun it; an unbounded queue would then grow until the process runs out of memory. Here
one FIFO keeps the arrival order the mission state machine relies on, and refuses a new message when full:

* stream messages (pose, reference, command, telemetry, supervisor state: each is superseded by the next
  one within 50 ms) are refused once ``max_items // 4`` are waiting;
* event messages (transitions, goal and fault events: a lost one changes a mission's record) are refused
  only at ``max_items``, so a stream flood never crowds them out.

Every refusal is counted per topic (``GET /api/v1/health``: ``inbox_dropped_<topic>``) and logged at most
once per :data:`LOG_EVERY_S` with the totals, so a flood cannot flood the log as well.

Wake-ups: a message wakes the worker only when it completes something: an event, or a supervisor state
(the supervisor publishes it once the frame's pose, reference and command are there, so it closes the
frame). Pose, reference, command and telemetry are queued silently and handled with the next batch
(:meth:`BoundedInbox.drain`), at the latest when the worker's wait ends. Each robot sends five streams at
20 Hz; waking the worker for each message cost a thread switch and a handover of the interpreter lock per
message (about 30 us of CPU here, three times what handling the message costs). Waking once per frame
instead leaves the order as it was: the worker still handles every message in arrival order. A backlog of
half the stream limit wakes it as well, so that waiting for a batch never brings a small inbox
(``GOALREACH_INBOX_MAX`` near its minimum) close to refusing a stream message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

from shared.bus import Received
from shared.keys import Topic

log = logging.getLogger(__name__)

EVENT_TOPICS = frozenset({Topic.TRANSITION, Topic.GOAL_EVENT, Topic.FAULT_EVENT})
WAKE_TOPICS = EVENT_TOPICS | {Topic.SUPERVISOR}  # the messages that wake the worker (module docstring)
LOG_EVERY_S = 5.0


class BoundedInbox:
    """A bounded FIFO of :class:`~shared.bus.Received` that Zenoh threads push into and one thread drains."""

    def __init__(self, max_items: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_items = max_items
        self.max_streams = max(1, max_items // 4)
        self.wake_at = max(1, self.max_streams // 2)  # a backlog that wakes the worker (module docstring)
        self._items: deque[Received] = deque()
        self._ready = threading.Condition(threading.Lock())
        self._clock = clock
        self.dropped: Counter[str] = Counter()
        self.high_water = 0
        self._last_log = -1.0e18

    def push(self, item: Received) -> None:
        """Queue ``item``, or count and drop it when the inbox is full for its kind (never blocks)."""
        with self._ready:
            n = len(self._items)
            limit = self.max_items if item.topic in EVENT_TOPICS else self.max_streams
            if n >= limit:
                self.dropped[item.topic.value] += 1
                now = self._clock()
                if now - self._last_log < LOG_EVERY_S:
                    return
                self._last_log = now
                totals = dict(self.dropped)
            else:
                self._items.append(item)
                if n >= self.high_water:
                    self.high_water = n + 1
                if item.topic in WAKE_TOPICS or n + 1 >= self.wake_at:
                    self._ready.notify()
                return
        # Logged outside the lock: a slow log handler must not stall the other Zenoh callbacks.
        log.warning("mission bridge inbox full (%d waiting): dropped so far %s", n, totals)

    def drain(self, timeout_s: float) -> list[Received]:
        """Everything waiting, oldest first, once a message of :data:`WAKE_TOPICS` or a backlog of
        ``wake_at`` is there, or ``timeout_s`` has passed (then possibly nothing)."""
        with self._ready:
            waiting = self._items
            if len(waiting) < self.wake_at and not any(item.topic in WAKE_TOPICS for item in waiting):
                self._ready.wait(timeout_s)
            items = list(self._items)
            self._items.clear()
            return items

    def counters(self) -> dict[str, int]:
        with self._ready:
            out = {f"dropped_{topic}": n for topic, n in sorted(self.dropped.items())}
            out["depth"] = len(self._items)
            out["high_water"] = self.high_water
            return out

    def __len__(self) -> int:
        with self._ready:
            return len(self._items)
