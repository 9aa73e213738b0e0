"""Greedy evaluation of the planner on a fixed, seeded goal set (paper tables 2, 9 and 10), and the metrics.

Protocol (decisions; the paper gives only evalEpisodes = 1000 and a "fixed evaluation-goal set"):

* episode i of seed S: start at rest at a uniform position in the central square of the workspace, heading
  uniform in [-pi, pi); goal at a distance uniform in [eval_d_min_m, eval_d_max_m] (2-12 m) and a uniform
  bearing. The set depends only on (S, number of episodes): every controller and every execution mode is
  scored on the same goals.
* the controller acts every dt on (d, e, v, omega) through equation 5; when d <= goalTol the reference
  brakes to rest (:func:`episodes.brake_move`; under the stopping governor, ours, v coasts while its rest
  point is still short of the goal, :func:`governors.goal_brake_step`) and the episode ends at rest.
  Failure: timeout or leaving the workspace (:func:`episodes.termination`, the rule training uses).

Metrics (per episode, then averaged over episodes; ``position_rmse_m`` and the time metrics over the
successful episodes):

=========================  =================================================================================
success_rate               fraction of episodes that reach d <= goalTol (0-1)
position_rmse_m            sqrt(mean(final error^2)), final error = distance from the goal where it rests
time_to_goal_s             time from the start until at rest after reaching the goal
time_to_goal_ratio         time_to_goal / time of the reference manoeuvre (turn in place, then drive
                           straight, both rest-to-rest bang-bang under the same limits)
heading_flips              reversals of the turning direction: sign changes of omega, ignoring
                           |omega| <= omega_db
tv_omega_radps             total variation sum_t |omega_{t+1} - omega_t| over the episode
near_goal_osc_radps        the same total variation restricted to d <= near_goal_m (1 m), braking included
violations                 steps (all episodes) breaking a limit of table 3: |v|, |omega| outside their
                           bounds, |dv/dt| > a_v, |domega/dt| > a_omega (except the documented zero-lock
                           clamp), or a position outside the workspace
hysteresis_active_pct      percent of decision steps where hysteresis changed the raw greedy action
zero_lock_active_pct       percent of decision steps where zero-lock changed the transition
stop_governor_active_pct   (ours) percent of decision steps where the stopping governor lowered a_v
turn_governor_active_pct   (ours) percent of decision steps where the turn governor changed a_omega
=========================  =================================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from services.planner.decision import Decision
from services.planner.episodes import (
    FAILED,
    REACHED,
    RUNNING,
    TIMEOUT,
    Starts,
    brake_move,
    left_workspace,
    outcome_code,
    sample_starts,
    termination,
)
from services.planner.features import goal_features
from services.planner.kinematics import kinematics
from services.planner.ops import VECTOR
from shared.params import PlannerParams

FloatArray = npt.NDArray[np.float64]

# The task metrics (the paper's figures), then how often each policy-side mechanism acted.
TASK_METRIC_KEYS = (
    "success_rate",
    "position_rmse_m",
    "time_to_goal_s",
    "time_to_goal_ratio",
    "heading_flips",
    "tv_omega_radps",
    "near_goal_osc_radps",
    "violations",
)
METRIC_KEYS = (
    *TASK_METRIC_KEYS,
    "hysteresis_active_pct",
    "zero_lock_active_pct",
    "stop_governor_active_pct",
    "turn_governor_active_pct",
)


class Controller(Protocol):
    def decide(self, d: Any, e: Any, v: Any, w: Any) -> Decision: ...


def governs_the_brake(controller: Controller) -> bool:
    """Whether the controller's post-goal brake is the stopping governor's
    (:func:`governors.goal_brake_step`)."""
    return bool(getattr(controller, "governed_brake", False))


def eval_starts(p: PlannerParams, episodes: int, seed: int) -> Starts:
    """The fixed evaluation goal set of ``seed`` (see the module doc)."""
    rng = np.random.default_rng([seed, 0x60A1])  # a stream apart from training's, whatever the seed
    return sample_starts(rng, episodes, p, d_min_m=p.eval_d_min_m, d_max_m=p.eval_d_max_m, rest_fraction=1.0)


def bang_bang_time(distance: Any, v_max: float, a_acc: float, a_dec: float) -> FloatArray:
    """Minimum time to cover ``distance`` from rest to rest with |v| <= v_max, accel a_acc, decel a_dec."""
    dist = np.abs(np.asarray(distance, dtype=np.float64))
    ramp = 0.5 * v_max**2 * (1.0 / a_acc + 1.0 / a_dec)
    cruise = v_max / a_acc + v_max / a_dec + (dist - ramp) / v_max
    v_peak = np.sqrt(2.0 * dist * a_acc * a_dec / (a_acc + a_dec))
    triangle = v_peak / a_acc + v_peak / a_dec
    return np.asarray(np.where(dist >= ramp, cruise, triangle), dtype=np.float64)


def reference_time(d0: Any, e0: Any, p: PlannerParams) -> FloatArray:
    """The reference manoeuvre: turn in place by |e_0|, then drive d_0 straight and stop."""
    turn = bang_bang_time(e0, p.omega_max_radps, p.a_omega_max_radps2, -p.a_omega_min_radps2)
    drive = bang_bang_time(d0, p.v_max_mps, p.a_v_max_mps2, -p.a_v_min_mps2)
    return turn + drive


@dataclass
class EpisodeStats:
    """Per-episode results of a rollout (arrays over episodes)."""

    outcome: npt.NDArray[np.int8]
    final_error_m: FloatArray
    time_s: FloatArray
    reference_s: FloatArray
    flips: FloatArray
    tv_omega: FloatArray
    near_goal_tv: FloatArray
    violations: FloatArray
    hysteresis_steps: FloatArray
    zero_lock_steps: FloatArray
    stop_governor_steps: FloatArray
    turn_governor_steps: FloatArray
    modified_steps: FloatArray
    decision_steps: FloatArray
    clamp_max_jump_radps: float
    trajectories: list[dict[str, list[float]]] = field(default_factory=list)

    @property
    def success(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.outcome == REACHED)


def rollout(controller: Controller, starts: Starts, p: PlannerParams, *, record: int = 0) -> EpisodeStats:
    """Run every episode of ``starts`` to its end (at rest after the goal, timeout or workspace failure)."""
    n = len(starts)
    governed = governs_the_brake(controller)
    x, y, th = starts.x.copy(), starts.y.copy(), starts.theta.copy()
    v, w = starts.v.copy(), starts.w.copy()
    gx, gy = starts.gx, starts.gy
    d, e = goal_features(VECTOR, x, y, th, gx, gy)
    t_ref = reference_time(d, e, p)
    phase = np.zeros(n, dtype=np.int8)  # 0 driving, 1 braking after the goal, 2 done
    outcome = np.full(n, RUNNING, dtype=np.int8)
    steps = np.zeros(n)
    drive_steps = np.zeros(n)
    flips = np.zeros(n)
    tv = np.zeros(n)
    near_tv = np.zeros(n)
    violations = np.zeros(n)
    hyst = np.zeros(n)
    lock = np.zeros(n)
    stop_gov = np.zeros(n)
    turn_gov = np.zeros(n)
    modified = np.zeros(n)
    last_sign = np.zeros(n)
    clamp_jump = 0.0
    dv_max = max(p.a_v_max_mps2, -p.a_v_min_mps2) * p.dt_s * (1 + 1e-9) + 1e-12
    dw_max = max(p.a_omega_max_radps2, -p.a_omega_min_radps2) * p.dt_s * (1 + 1e-9) + 1e-12
    traj: list[dict[str, list[float]]] = [
        {"x": [float(x[i])], "y": [float(y[i])], "v": [float(v[i])], "omega": [float(w[i])]}
        for i in range(min(record, n))
    ]
    while True:
        drive = np.flatnonzero(phase == 0)
        brake = np.flatnonzero(phase == 1)
        if len(drive) == 0 and len(brake) == 0:
            break
        idx = np.concatenate([drive, brake])
        x1 = np.empty(len(idx))
        y1, th1, v1, w1 = x1.copy(), x1.copy(), x1.copy(), x1.copy()
        clamp = np.zeros(len(idx), dtype=bool)
        nd = len(drive)
        if nd:
            dec = controller.decide(d[drive], e[drive], v[drive], w[drive])
            x1[:nd], y1[:nd], th1[:nd], v1[:nd], w1[:nd] = kinematics(
                VECTOR, x[drive], y[drive], th[drive], v[drive], w[drive], dec.a_v, dec.a_w, p, dec.omega_zero
            )
            clamp[:nd] = dec.omega_zero
            hyst[drive] += dec.hysteresis_active
            lock[drive] += dec.zero_lock_active
            stop_gov[drive] += dec.stop_governor_active
            turn_gov[drive] += dec.turn_governor_active
            modified[drive] += (
                dec.hysteresis_active
                | dec.zero_lock_active
                | dec.stop_governor_active
                | dec.turn_governor_active
            )
            drive_steps[drive] += 1
        if len(brake):
            goal = (gx[brake], gy[brake]) if governed else None
            x1[nd:], y1[nd:], th1[nd:], v1[nd:], w1[nd:] = brake_move(
                VECTOR, x[brake], y[brake], th[brake], v[brake], w[brake], p, goal
            )
        # metrics of this step
        dw = w1 - w[idx]
        tv[idx] += np.abs(dw)
        near_tv[idx] += np.where(d[idx] <= p.near_goal_m, np.abs(dw), 0.0)
        sgn = np.where(np.abs(w1) > p.omega_db_radps, np.sign(w1), 0.0)
        flips[idx] += (sgn != 0) & (last_sign[idx] != 0) & (sgn != last_sign[idx])
        last_sign[idx] = np.where(sgn != 0, sgn, last_sign[idx])
        outside = left_workspace(VECTOR, x1, y1, p)
        bad = (
            (v1 < p.v_min_mps - 1e-12)
            | (v1 > p.v_max_mps + 1e-12)
            | (w1 < p.omega_min_radps - 1e-12)
            | (w1 > p.omega_max_radps + 1e-12)
            | (np.abs(v1 - v[idx]) > dv_max)
            | ((np.abs(dw) > dw_max) & ~clamp)
            | outside
        )
        violations[idx] += bad
        if clamp.any():
            clamp_jump = max(clamp_jump, float(np.abs(dw[clamp]).max()))
        x[idx], y[idx], th[idx], v[idx], w[idx] = x1, y1, th1, v1, w1
        d[idx], e[idx] = goal_features(VECTOR, x1, y1, th1, gx[idx], gy[idx])
        steps[idx] += 1
        for i in range(len(traj)):
            if phase[i] < 2:
                for key, arr in (("x", x), ("y", y), ("v", v), ("omega", w)):
                    traj[i][key].append(float(arr[i]))
        # phase changes
        if nd:
            reached, failed, timed_out = termination(VECTOR, d[drive], outside[:nd], drive_steps[drive], p)
            outcome[drive] = outcome_code(VECTOR, reached, failed, timed_out)
            phase[drive[reached]] = 1
            phase[drive[failed | timed_out]] = 2
        at_rest = (phase == 1) & (v == 0.0) & (w == 0.0)
        phase[at_rest] = 2
    final = np.hypot(gx - x, gy - y)
    return EpisodeStats(
        outcome=outcome,
        final_error_m=final,
        time_s=steps * p.dt_s,
        reference_s=t_ref,
        flips=flips,
        tv_omega=tv,
        near_goal_tv=near_tv,
        violations=violations,
        hysteresis_steps=hyst,
        zero_lock_steps=lock,
        stop_governor_steps=stop_gov,
        turn_governor_steps=turn_gov,
        modified_steps=modified,
        decision_steps=drive_steps,
        clamp_max_jump_radps=clamp_jump,
        trajectories=traj,
    )


def summarize(stats: EpisodeStats) -> dict[str, float]:
    """The metric dictionary of METRIC_KEYS (plus a few counts) from per-episode results."""
    ok = stats.success
    n_ok = int(ok.sum())
    decisions = float(stats.decision_steps.sum())

    def mean_ok(values: FloatArray) -> float:
        return float(np.mean(values[ok])) if n_ok else math.nan

    def pct(steps: FloatArray) -> float:
        return 100.0 * float(steps.sum()) / decisions if decisions else 0.0

    return {
        "success_rate": float(ok.mean()) if len(ok) else math.nan,
        "position_rmse_m": float(np.sqrt(np.mean(np.square(stats.final_error_m[ok])))) if n_ok else math.nan,
        "time_to_goal_s": mean_ok(stats.time_s),
        "time_to_goal_ratio": mean_ok(stats.time_s / stats.reference_s),
        "heading_flips": float(np.mean(stats.flips)),
        "tv_omega_radps": float(np.mean(stats.tv_omega)),
        "near_goal_osc_radps": float(np.mean(stats.near_goal_tv)),
        "violations": int(stats.violations.sum()),
        "hysteresis_active_pct": pct(stats.hysteresis_steps),
        "zero_lock_active_pct": pct(stats.zero_lock_steps),
        "stop_governor_active_pct": pct(stats.stop_governor_steps),
        "turn_governor_active_pct": pct(stats.turn_governor_steps),
        "episodes": len(ok),
        "timeouts": int(np.sum(stats.outcome == TIMEOUT)),
        "workspace_failures": int(np.sum(stats.outcome == FAILED)),
        "final_error_max_m": float(stats.final_error_m[ok].max()) if n_ok else math.nan,
        "zero_lock_max_jump_radps": stats.clamp_max_jump_radps,
    }


def evaluate(
    controller: Controller, p: PlannerParams, episodes: int, seed: int, record: int = 0
) -> tuple[dict[str, float], EpisodeStats]:
    stats = rollout(controller, eval_starts(p, episodes, seed), p, record=record)
    return summarize(stats), stats
