"""The localization service (pose stand-in source) on the bus.

Contract
--------
| key | direction | model | rate |
|---|---|---|---|
| goalreach/<id>/truth | in | Truth | 20 Hz (the simulated robot's frames) |
| goalreach/<id>/fault | in | Fault | the pose faults and clear |
| goalreach/<id>/goal_event | in | GoalEvent | for at_goal fault triggers |
| goalreach/<id>/pose | out | Pose | one per frame, stamp = the frame's robot time |
| goalreach/<id>/fault_event | out | FaultEvent | armed / applied / cleared |
| goalreach/<id>/alive/localization | token | | while running |

One pose is published for every frame, valid or not, so a lockstep chain never waits on a lost track.
Messages are handled in the Zenoh callbacks under one lock and the pose is published from there: a frame
starts the lockstep critical path, where a hand-off to a worker thread cost a thread wake-up per frame.
"""

from __future__ import annotations

import logging
import threading

from services.localization.core import PoseStandin
from shared.bus import Bus, CallbackGate, Received
from shared.faults import FaultSchedule
from shared.keys import Topic
from shared.messages import POSE_FAULTS, Fault, FaultEvent, GoalEvent, GoalStatus, Pose, Truth
from shared.settings import Settings

log = logging.getLogger(__name__)


class LocalizationNode:
    def __init__(self, bus: Bus, settings: Settings, standin: PoseStandin) -> None:
        self.bus = bus
        self.standin = standin
        self.faults = FaultSchedule(POSE_FAULTS)
        self._gate = CallbackGate()
        self._pub_pose = bus.publisher(Topic.POSE)
        self._pub_event = bus.publisher(Topic.FAULT_EVENT)
        for topic in (Topic.TRUTH, Topic.FAULT, Topic.GOAL_EVENT):
            bus.subscribe(topic, self._gate.wrap(self.handle))
        bus.declare_alive()

    def handle(self, item: Received) -> None:
        msg = item.msg
        if isinstance(msg, Truth):
            self._frame(msg)
        elif isinstance(msg, Fault):
            if self.faults.add(msg):
                self._event(msg, "armed", msg.stamp_s)
        elif isinstance(msg, GoalEvent) and msg.status == GoalStatus.REACHED and not msg.is_safe_site:
            self.faults.goal_reached(msg.goal_index, msg.mission_id)

    def _event(self, fault: Fault, action: str, stamp_s: float) -> None:
        self._pub_event.put(
            FaultEvent(
                stamp_s=stamp_s,
                fault_id=fault.fault_id,
                kind=fault.kind,
                action=action,
                service="localization",
            )
        )

    def _frame(self, truth: Truth) -> None:
        applied, cleared = self.faults.update(truth.stamp_s)
        for entry in applied:
            log.warning("pose fault %s applied at %.2f s", entry.fault.kind.value, truth.stamp_s)
            self._event(entry.fault, "applied", truth.stamp_s)
        for entry in cleared:
            self._event(entry.fault, "cleared", truth.stamp_s)
        est = self.standin.process(truth.stamp_s, truth.x_m, truth.y_m, truth.theta_rad, self.faults.active)
        self._pub_pose.put(
            Pose(
                stamp_s=truth.stamp_s,
                seq=truth.seq,
                x_m=est.x_m,
                y_m=est.y_m,
                theta_rad=est.theta_rad,
                valid=est.valid,
                tracking=est.tracking,
                resets=est.resets,
                source="standin",
            )
        )

    def run(self, stop: threading.Event) -> None:
        """The callbacks do the work; hold the service up until ``stop``."""
        while not stop.wait(0.5):  # a bounded wait, so the signal handler that sets ``stop`` always runs
            pass
        self._gate.close()
