"""When injected faults take effect and expire: one schedule used by every service that applies faults.

The target service (the localization for pose faults, the robot for wheel faults) keeps a
:class:`FaultSchedule`. Triggers are evaluated by the target itself, in robot time, so an ``at_goal`` or
``at_time`` fault fires at the same point of a lockstep run however fast the machine is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal, Protocol

from shared.messages import Fault, FaultEvent, FaultKind, GoalEvent, GoalStatus, Message

log = logging.getLogger(__name__)


@dataclass
class ActiveFault:
    """A fault in effect since ``applied_at_s`` (robot time)."""

    fault: Fault
    applied_at_s: float

    def expired(self, now_s: float) -> bool:
        duration = self.fault.duration_s
        return duration is not None and now_s >= self.applied_at_s + duration - 1e-9


@dataclass
class FaultSchedule:
    """Pending and active faults of one service, filtered to the kinds it handles."""

    kinds: frozenset[FaultKind]
    pending: list[Fault] = field(default_factory=list)
    active: list[ActiveFault] = field(default_factory=list)
    goals_reached: set[tuple[str, int]] = field(default_factory=set)

    def accepts(self, fault: Fault) -> bool:
        return fault.kind in self.kinds or fault.kind == FaultKind.CLEAR

    def add(self, fault: Fault) -> bool:
        """Queue a fault; False when this service does not handle its kind."""
        if not self.accepts(fault):
            return False
        if fault.trigger.type == "at_goal" and not fault.mission_id:
            # Goals reached before this fault was armed must not fire it.
            self.goals_reached.clear()
        self.pending.append(fault)
        return True

    def goal_reached(self, goal_index: int, mission_id: str = "") -> None:
        """Record goal ``goal_index`` of ``mission_id`` as reached; ``at_goal`` fires on the next update.

        Only reached goals count (not aborted ones, not the safe site). A fault with a ``mission_id`` fires
        only for that mission's goals; one without fires on the first mission that reaches the goal after it
        was armed.
        """
        if goal_index >= 0:
            self.goals_reached.add((mission_id, goal_index))

    def _goal_due(self, fault: Fault) -> bool:
        index = fault.trigger.goal_index
        if fault.mission_id:
            return (fault.mission_id, index) in self.goals_reached
        return any(i == index for _, i in self.goals_reached)

    def update(self, now_s: float) -> tuple[list[ActiveFault], list[ActiveFault]]:
        """Fire due triggers and expire finished faults; return (newly applied, newly cleared)."""
        applied: list[ActiveFault] = []
        cleared: list[ActiveFault] = []
        still: list[Fault] = []
        for fault in self.pending:
            trig = fault.trigger
            due = (
                trig.type == "now"
                or (trig.type == "at_time" and trig.at_s is not None and now_s >= trig.at_s - 1e-9)
                or (trig.type == "at_goal" and self._goal_due(fault))
            )
            if not due:
                still.append(fault)
            elif fault.kind == FaultKind.CLEAR:
                cleared.extend(self.active)
                self.active = []
            else:
                entry = ActiveFault(fault, now_s)
                self.active.append(entry)
                applied.append(entry)
        self.pending = still
        for entry in list(self.active):
            if entry.expired(now_s):
                self.active.remove(entry)
                cleared.append(entry)
        return applied, cleared

    def of_kind(self, kind: FaultKind) -> list[ActiveFault]:
        return [a for a in self.active if a.fault.kind == kind]


class EventPublisher(Protocol):
    def put(self, msg: FaultEvent) -> None: ...


class FaultReporter:
    """A target service's fault schedule plus its reports on ``fault_event``: arms the faults addressed to
    it, counts reached goals for ``at_goal`` triggers, applies and clears them in robot time, and publishes
    armed / applied / cleared for each (the camera's and the localization's shared plumbing)."""

    def __init__(self, publisher: EventPublisher, kinds: frozenset[FaultKind], service: str) -> None:
        self.schedule = FaultSchedule(kinds)
        self._pub = publisher
        self.service = service

    @property
    def active(self) -> list[ActiveFault]:
        return self.schedule.active

    def take(self, msg: Message) -> bool:
        """Handle a fault or a goal event (True); anything else is not for the reporter (False)."""
        if isinstance(msg, Fault):
            if self.schedule.add(msg):
                self.report(msg, "armed", msg.stamp_s)
            return True
        if isinstance(msg, GoalEvent):
            if msg.status == GoalStatus.REACHED and not msg.is_safe_site:
                self.schedule.goal_reached(msg.goal_index, msg.mission_id)
            return True
        return False

    def update(self, stamp_s: float) -> None:
        """Apply and clear what is due at robot time ``stamp_s``, reporting each change."""
        applied, cleared = self.schedule.update(stamp_s)
        for entry in applied:
            log.warning("%s fault %s applied at %.2f s", self.service, entry.fault.kind.value, stamp_s)
            self.report(entry.fault, "applied", stamp_s)
        for entry in cleared:
            self.report(entry.fault, "cleared", stamp_s)

    def report(self, fault: Fault, action: Literal["armed", "applied", "cleared"], stamp_s: float) -> None:
        self._pub.put(
            FaultEvent(
                stamp_s=stamp_s, fault_id=fault.fault_id, kind=fault.kind, action=action, service=self.service
            )
        )
